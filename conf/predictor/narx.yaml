# Ablation: an MLP (NARX) predictor, no recurrent state: u(k), u(k-1), q(k), q(k)-q(k-1) in.
_target_: mobile_nn.models.narx.NARXPredictor
_partial_: true
name: narx
hidden: 6
features: pose
activation: bipolar
init_scale: 0.5
