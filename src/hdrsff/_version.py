"""The version of hdrsff (the one place it is written, beside pyproject.toml's)."""
__version__ = "0.1.0"
