"""Reports of runs: metrics, CSV/JSON, and PNG figures."""
