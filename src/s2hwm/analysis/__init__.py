"""Experiment analysis: Table 1 statistics, tables, learning curves, event and code analyses,
and the HTML report, all computed from saved run directories."""
