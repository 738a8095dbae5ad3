"""The compiled per-pattern kernels agree with the TorchScript rules they replace."""
import pytest
import torch

from mobile_nn import ckernels
from mobile_nn.control import _online_epoch_sgd
from mobile_nn.models.elman import ModifiedElman, _sgd_epoch
from mobile_nn.models.mlp import MLPController
from mobile_nn.robot import Unicycle
from mobile_nn.scaling import Scaling
from mobile_nn.signals import HybridPRBS
from mobile_nn.trajectories import Lemniscate

SC = Scaling.from_design((-0.45, 1.45), ((-0.25, -1.25, -4.85), (1.75, 1.25, 2.05)), 0.1, 0.306)


@pytest.fixture(scope="module", autouse=True)
def built():
    ckernels.set_mode("c")  # fail loudly here if the machine cannot build them
    assert ckernels.get() is not None
    yield
    ckernels.set_mode("auto")


def _weights(m, names):
    return [getattr(m, k).detach().clone() for k in names]


@pytest.mark.parametrize("parallel", [False, True])
def test_elman_epoch_matches_torchscript(parallel):
    data = HybridPRBS(n_sequences=2, n_patterns=60).generate(Unicycle(), torch.Generator().manual_seed(3))
    m = ModifiedElman(SC, generator=torch.Generator().manual_seed(1), context_gain_max=None)
    names = ("VH", "VC", "Vb", "W", "Wb")
    a, b = _weights(m, names), _weights(m, names)
    rest = (m.alpha, m.beta, m.u_centre, m.u_scale, m.q_centre, m.q_scale, m.d_scale)
    for _ in range(3):
        sq_c, fin_c = ckernels.elman_sgd_epoch(data.u, data.q, *a, *rest, 0.1, parallel)
        sq_t, fin_t = _sgd_epoch(data.u, data.q, *b, *rest, 0.1, parallel)
        assert fin_c and fin_t
        assert sq_c == pytest.approx(float(sq_t), rel=1e-10)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, rtol=0, atol=1e-11)
    assert not torch.equal(a[0], m.VH.detach())  # it did train


@pytest.mark.parametrize("literal", [False, True])
def test_controller_epoch_matches_torchscript(literal):
    p = ModifiedElman(SC, generator=torch.Generator().manual_seed(2))
    c = MLPController(SC, generator=torch.Generator().manual_seed(4))
    ref = Lemniscate().reference(80, 0.1, lookahead=8)
    qr1, qr2 = ref.q_ext[1:81], ref.q_ext[2:82]
    q0 = torch.tensor(Lemniscate().start_pose(), dtype=torch.float64) + \
        0.05 * torch.randn((5, 3), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    names = ("V", "Vb", "W", "Wb")
    a, b = _weights(c, names), _weights(c, names)
    rest = (c.u_centre, c.u_scale, c.d_scale2, p.VH, p.VC, p.Vb, p.W, p.Wb, p.alpha, p.beta, p.q_centre,
            p.q_scale, p.d_scale)
    # one epoch: this controller is far from trained, so per-step SGD is chaotic and a
    # last-bit difference (libm's tanh vs torch's) grows over several epochs
    for _ in range(1):
        sq_c, msq_c, fin_c = ckernels.mlp_online_epoch(q0, qr1, (qr2 - qr1).contiguous(), *a, *rest, 0.05,
                                                       literal, 0.1, 0.306)
        with torch.no_grad():
            sq_t, msq_t, fin_t = _online_epoch_sgd(q0, qr1, qr2 - qr1, *b, *rest, 0.05, literal, 0.1, 0.306)
        assert fin_c and fin_t
        assert sq_c == pytest.approx(float(sq_t), rel=1e-10)
        assert msq_c == pytest.approx(float(msq_t), rel=1e-10)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, rtol=0, atol=1e-12)
    assert not torch.equal(a[0], c.V.detach())  # it did train


def test_non_float64_falls_back():
    m = ModifiedElman(SC, dtype=torch.float32)
    u = torch.zeros((1, 4, 2), dtype=torch.float32)
    q = torch.zeros((1, 5, 3), dtype=torch.float32)
    out = ckernels.elman_sgd_epoch(u, q, m.VH, m.VC, m.Vb, m.W, m.Wb, m.alpha, m.beta, m.u_centre, m.u_scale,
                                   m.q_centre, m.q_scale, m.d_scale, 0.1, False)
    assert out is None


def test_modes():
    with pytest.raises(ValueError, match="kernels must be one of"):
        ckernels.set_mode("gpu")
    ckernels.set_mode("torch")
    assert ckernels.get() is None
    ckernels.set_mode("c")
