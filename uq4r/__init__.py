"""uq4r: UniQuery4R -- feed-forward 4D reconstruction from a single query."""
from uq4r.registry import (  # noqa: F401
    BACKBONES,
    DATASETS,
    DECODERS,
    FLOW_PARAMS,
    HEADS,
    LOSSES,
    METRICS,
)

__version__ = "0.1.0"
