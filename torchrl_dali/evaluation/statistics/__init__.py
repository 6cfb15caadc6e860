"""The results table, its files and the rliable aggregates (IQM, probability of improvement)."""
