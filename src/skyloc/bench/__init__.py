"""`skyloc benchmark`: every method of the registries, learnt and evaluated on each flight pair, in one table.

- `methods`: the method names (an estimator, and for per-sub-map estimators each sub-map search);
- `runner`: one (flight × estimator) run, and running them in order, in local processes or on Ray;
- `metrics`: the papers' figures of one run;
- `report`: the markdown and JSON tables, the trajectory plots and the summary figure.
"""
