"""eval: the evaluation protocol, the released benchmarks and the metrics (``uq4r eval``).

Only ``directions`` registers components (the ``METRICS`` entries); it is imported here because
``uq4r.register_components`` fills the registries by importing this package.
"""

from uq4r.eval import directions  # noqa: F401  (registers METRICS)
