# torch.optim.SGD: the paper's per-step gradient rule (controller.mode=per_pattern).
_target_: torch.optim.SGD
_partial_: true
