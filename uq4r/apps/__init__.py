"""apps: the sub-commands that are no package's own: ``uq4r quickstart`` (train, evaluate, draw),
``uq4r view`` (3D viewer of a predict folder) and ``uq4r check-parity`` (backbones against
reference fixtures). ``uq4r/cli.py`` dispatches to them by name."""
