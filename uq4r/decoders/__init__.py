"""decoders: registered components (every module here is imported so it registers)."""

from uq4r.registry import import_submodules

__all__ = import_submodules(__name__, __path__)
