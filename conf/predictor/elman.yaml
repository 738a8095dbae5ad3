# Modified Elman network 5-6-6-3 (eq. 10-13, context self-connections eq. 12).
_target_: mobile_nn.models.elman.ModifiedElman
_partial_: true
name: elman
hidden: 6
activation: bipolar        # bipolar | logistic | tanh
target: increment          # increment (default) | absolute (the paper's literal output)
features: trig             # trig: [VR, VL, x, y, cos, sin] | pose: [VR, VL, x, y, theta] (the paper)
alpha_range: [0.0, 1.0]    # alpha, beta drawn once, kept fixed
beta_range: [0.0, 1.0]
context_gain_max: 2.0      # cap on beta/(1-alpha); null = the paper's free draw
init_scale: 0.5
