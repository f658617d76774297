"""The Lightning callbacks of training (``conf/callbacks/``): the validation BEV figures and the DDP replica
check."""
