"""uq4r: UniQuery4R -- feed-forward 4D reconstruction from a single query.

``uq4r.create_model("uq4r_tiny")`` builds a model from a shipped config; the registries
(``uq4r.BACKBONES`` ...) list every component a config can name.
"""
from uq4r.registry import (  # noqa: F401
    ALL_REGISTRIES,
    BACKBONES,
    DATASETS,
    DECODERS,
    FLOW_PARAMS,
    HEADS,
    LOSSES,
    METRICS,
)

# importing the component packages runs their registration decorators
from uq4r import backbones, decoders, heads  # noqa: F401,E402
from uq4r import losses, data, eval  # noqa: F401,E402
from uq4r.config import create_model, list_configs, load_config  # noqa: E402
from uq4r.model import EncodedClip, QueryOutput, UniQuery4R  # noqa: E402
from uq4r.predict import Predictor  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "create_model",
    "list_configs",
    "load_config",
    "UniQuery4R",
    "EncodedClip",
    "QueryOutput",
    "Predictor",
    "BACKBONES",
    "DECODERS",
    "HEADS",
    "FLOW_PARAMS",
    "LOSSES",
    "DATASETS",
    "METRICS",
]
