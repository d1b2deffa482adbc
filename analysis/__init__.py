"""``paco analyze``: the paper's figures and tables, from runs, checkpoints and the paper itself.

`analysis.loader` reads every input (run folders, checkpoints, ``paco extend`` reports and the
paper's numbers in ``analysis/data``); each other module draws one view from what it loads.
"""
