"""The report stage's figures and tables."""
