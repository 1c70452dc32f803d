"""YAML presets validated by lift_core.config (a package so the presets ship with an installed project)."""
