"""mobile_nn.layout: the same values as the plain ops, with each feature's robots together."""
import torch

from mobile_nn.control import NeuralPolicy, closed_loop
from mobile_nn.layout import cat_features, linear, stack_features, stack_steps, zeros
from mobile_nn.robot import Unicycle


def _feature_major(x: torch.Tensor) -> bool:
    return x.mT.is_contiguous()


def test_helpers_match_the_plain_ops_and_keep_features_together():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5, 3, generator=g), torch.randn(5, 2, generator=g)
    W = torch.randn(4, 5, generator=g)
    cases = [(cat_features((a, b)), torch.cat((a, b), -1)),
             (stack_features((a[:, 0], a[:, 1])), torch.stack((a[:, 0], a[:, 1]), -1)),
             (linear(torch.cat((a, b), -1), W), torch.cat((a, b), -1) @ W.mT),
             (stack_steps([a, 2 * a, 3 * a]), torch.stack([a, 2 * a, 3 * a], -2))]
    for got, want in cases:
        torch.testing.assert_close(got, want)
    for got, _ in cases[:3]:
        assert _feature_major(got)
    assert stack_steps([a, a]).movedim(-2, 0).mT.is_contiguous()  # each step's record is one block
    assert _feature_major(zeros(a, (7,), 6)) and zeros(a, (7,), 6).shape == (7, 6)
    # a single pose has no robot axis: the plain ops
    torch.testing.assert_close(cat_features((a[0], b[0])), torch.cat((a[0], b[0])))
    torch.testing.assert_close(linear(a[0], W[:, :3]), a[0] @ W[:, :3].mT)
    assert zeros(a, (), 6).shape == (6,)


def test_the_closed_loop_keeps_robots_together_and_matches_one_robot_at_a_time():
    from mobile_nn.models.mlp import MLPController
    from mobile_nn.scaling import Scaling

    sc = Scaling.from_design((-0.4, 1.4), [[-0.25, -1.25, -4.85], [1.75, 1.25, 2.05]], 0.1, 0.306)
    ctrl = MLPController(sc, generator=torch.Generator().manual_seed(1))
    plant = Unicycle()
    t = torch.arange(12, dtype=torch.float64)
    q_ref = torch.stack((0.1 * t, 0.05 * t, 0.01 * t), -1)
    q0 = torch.tensor([[0.0, 0.0, 0.1], [0.1, -0.1, 0.0], [0.0, 0.2, -0.2]], dtype=torch.float64)
    seen = []

    def policy(k, q):
        seen.append(_feature_major(q))
        return pol(k, q)
    pol = NeuralPolicy(ctrl, q_ref, q0)
    batch = closed_loop(policy, plant, q0, 8)
    assert all(seen)
    for i in range(3):
        one = closed_loop(NeuralPolicy(ctrl, q_ref, q0[i]), plant, q0[i], 8)
        torch.testing.assert_close(one.q, batch.q[i], rtol=1e-12, atol=1e-12)
