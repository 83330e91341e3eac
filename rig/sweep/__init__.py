"""`press sweep`: parameter studies of bench cases, serially or on Dask.

spec.py (sweep file schema and expansion into cases), overrides.py (key
paths into the machine, profile and controller files), case.py (one case on
the in-process bench -> one row), engine.py (serial, LocalCluster or an
existing scheduler), store.py (journal, parquet, csv), report.py (yield,
worst cases with their `press run` rerun, report.png), cli.py (the command).
"""
