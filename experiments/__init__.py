"""The experiment YAMLs, shipped as the data package sadp_mf.experiments (see pyproject.toml)."""
