"""The paper's tables from finished evaluation runs: Table 1 (``table1.py``: the baselines, ``make table1``) and
Table 2 (``table2.py``: the ablations, ``make ablations``), as Markdown, LaTeX and a figure
(``python -m pipelines.tables``)."""
