"""Probes, the encoder instrument, counterfactuals, reports and figures."""
