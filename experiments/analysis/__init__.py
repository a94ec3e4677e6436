"""Analysing runs: metrics as named reporters, OSPA/GOSPA, plots, a run folder's derived files."""
