"""io: what uq4r reads and writes on disk.

``torch_files`` (weights-only torch loads, atomic saves), ``state_dict`` (strict key and shape
matching), ``weights`` (published weight files: layouts, strict loading into a part),
``checkpoint`` (the uq4r checkpoint format), ``safety`` (``--out`` folders: markers, locks,
atomic publish), ``provenance`` (``run.json``) and ``export`` (``predictions.npz``, PLY).
Nothing here builds a model: ``uq4r.factory`` does, from these files.
"""
