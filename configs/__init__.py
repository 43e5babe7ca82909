"""Packaged YAML configs (a data package: read with da4ad.io.config.packaged_config)."""
