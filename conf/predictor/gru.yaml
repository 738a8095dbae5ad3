# Ablation: a GRU cell instead of the modified Elman context (increment output).
_target_: mobile_nn.models.gru.GRUPredictor
_partial_: true
name: gru
hidden: 6
features: pose             # pose | trig
init_scale: 0.5
