"""Research tools (App. B diagnostics, reports, probes, speed bench, results tables). None is needed to train or
evaluate; each runs as `python -m analysis.<name>` from the repository root."""
