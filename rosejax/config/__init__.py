"""Settings: the YAML loader (defaults, ``inherit_from``, ``--set``)."""

from rosejax.config.load import defaults, load_config, parse_override, save_config

__all__ = ["defaults", "load_config", "parse_override", "save_config"]
