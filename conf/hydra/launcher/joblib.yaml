# Joblib launcher (pip install 'mobile-nn[joblib]'): run sweep jobs in parallel local
# worker processes. Select with `hydra/launcher=joblib`; `hydra.launcher.n_jobs=N`.
#
# This file shadows the plugin's own `joblib` preset (a file in conf/ is found before the
# plugin's structured config), so it repeats every field of the plugin's schema; only
# n_jobs differs from the plugin default (-1 = one worker per CPU).
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2                 # concurrent jobs; each job uses `threads` torch threads
backend: null             # the launcher forces loky (processes) anyway
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
