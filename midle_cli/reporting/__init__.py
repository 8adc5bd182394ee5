"""The report: statistics, figures and verdicts of the paper's hypotheses, for simulated and real data.

``statistics`` holds the records and the scipy tests, ``hypotheses`` turns evaluation and model
tables into H1-H5, ``realdata`` analyses demos of a user study (H6), ``figures`` and
``trajectories`` draw the PNGs, ``render`` writes report.md, report.html and the terminal table.
Nothing here reads the store: the report stage hands in tables.
"""
