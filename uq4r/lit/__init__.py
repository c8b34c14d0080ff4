"""lit: training (LightningModule, DataModule, ``uq4r train``, ``fit_eval``, ``uq4r quickstart``); nothing here registers."""
