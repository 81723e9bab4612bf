"""Settings: the YAML loader (defaults, ``inherit_from``, ``--set``) and the typed schema
(:class:`Settings`, ``rosejax.config.schema``: every default once; default.yaml is written from it).
The core's parameters are built in ``rosejax.config.build`` and checked in ``rosejax.config.validate``
(not imported here: they import the core)."""

from rosejax.config.load import defaults, load_config, parse_override, save_config
from rosejax.config.schema import Settings

__all__ = ["Settings", "defaults", "load_config", "parse_override", "save_config"]
