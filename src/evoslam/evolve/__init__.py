"""Evolutionary optimisers over robot paths: chromosome, operators, the original GA."""
