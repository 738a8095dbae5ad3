# torch.optim.Adam (pair it with controller.lr ~ 0.015 and updates_per_epoch ~ 20).
_target_: torch.optim.Adam
_partial_: true
