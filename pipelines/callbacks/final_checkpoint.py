"""checkpoints/final.ckpt, and last.ckpt with it, at the step a run ends on.

Checkpoints follow validation, so with a max_steps that val_check_interval does not divide (5 and 2) last.ckpt
stayed at step 4 after "trained 5 steps". A run that ends on an epoch count instead (max_steps -1) validates at its
end, so nothing is added there."""

from __future__ import annotations

from lightning.pytorch.callbacks import ModelCheckpoint


class FinalCheckpoint(ModelCheckpoint):
    def __init__(self, dirpath: str, max_steps: int) -> None:
        steps = max_steps if max_steps > 0 else 0
        super().__init__(dirpath=dirpath, filename="final", enable_version_counter=False, save_top_k=1,
                         save_last=steps > 0, every_n_train_steps=steps, every_n_epochs=0)
