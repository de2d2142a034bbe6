"""Experiment sweeps: TOML specs, an SQLite store, local and Dask runners, reports."""
