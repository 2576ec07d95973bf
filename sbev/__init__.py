"""S-BEV localization: semantic bird's-eye-view signatures matched against a topological map."""

__version__ = "0.1.0"
