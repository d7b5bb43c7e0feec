"""The MJCF model of the AUV plant, shipped as the data package sadp_mf.assets (see pyproject.toml)."""
