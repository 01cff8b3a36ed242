"""The reports: the paper's figures and Table I, and the results beyond the paper.

A report asks the stage graph (`pipeline.graph`) for its stages, and renders only from the
results' cache entries into ``reports/``.
"""
