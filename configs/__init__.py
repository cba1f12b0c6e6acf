"""The default configuration and the dataset presets, installed as the package ``mgslam.configs``.

pyproject.toml maps this top-level folder onto ``mgslam.configs`` and ships its ``*.yaml`` files
as package data; ``mgslam.config`` reads them through ``importlib.resources``.
"""
