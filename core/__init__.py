"""The ground floor both layers stand on: the error type, the scene types, atomic writes, config composition,
geometry and the data-model contract. It imports nothing of ``modules/``, ``pipelines/`` or ``datamodules/``
(tests/architecture/test_import_rules.py checks it)."""
