"""The experiment loggers of training (``conf/logger/``)."""

from __future__ import annotations

from typing import Any

from lightning.pytorch.loggers import WandbLogger


class QuietWandbLogger(WandbLogger):
    """Lightning's WandbLogger without the ``anonymous=None`` it always hands to ``wandb.init``: wandb 0.31 prints
    a deprecation warning for any value of it, even in its silent mode (conf/logger/wandb.yaml)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self._wandb_init.get("anonymous") is None:
            self._wandb_init.pop("anonymous", None)
