"""The ring-road experiment of the paper's appendix: closed-loop evaluation, the report and the entry point
(``python -m pipelines.ring_road``). Its policies are model parts (``modules/ring_road/``), its expert stream a
LightningDataModule (``datamodules/ring_road.py``), its configs the ``conf/ring_road/`` tree."""
