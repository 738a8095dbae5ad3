"""Networks: predictors (models of the robot) and controllers."""
from ..checkpoint import load_into
from ..errors import CheckpointError
from ..scaling import Scaling
from .base import Controller, Predictor
from .elman import ModifiedElman
from .gru import GRUPredictor
from .mlp import MLPController
from .narx import NARXPredictor

__all__ = ["Controller", "Predictor", "ModifiedElman", "GRUPredictor", "NARXPredictor", "MLPController",
           "from_checkpoint"]


#: kind -> (class, metadata keys passed to the constructor)
_BUILDERS = {"elman": (ModifiedElman, ("hidden", "activation", "target", "features", "name")),
             "mlp": (MLPController, ("hidden", "inputs", "activation", "name", "v_max", "bound_knee", "feedforward",
                              "L", "Ts")),
             "gru": (GRUPredictor, ("hidden", "features", "name")),
             "narx": (NARXPredictor, ("hidden", "features", "activation", "name"))}
_BEFORE = {"mlp": {"bound_knee": 0.0}}  # what a key a checkpoint predates meant when it was saved


def from_checkpoint(payload: dict, path="checkpoint"):
    """Rebuild a model from a checkpoint's plain metadata and load its weights."""
    meta = payload.get("metadata") or {}
    kind = meta.get("kind")
    if kind not in _BUILDERS:
        raise CheckpointError(f"{path}: unknown model kind {kind!r} in its metadata")
    cls, keys = _BUILDERS[kind]
    try:
        sc = Scaling(**meta["scaling"])
        dtype = next(iter(payload["state_dict"].values())).dtype
        model = cls(sc, dtype=dtype, **{**_BEFORE.get(kind, {}), **{k: meta[k] for k in keys if k in meta}})
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: metadata does not describe a buildable model ({e})") from None
    load_into(model, payload, path)
    return model
