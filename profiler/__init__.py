"""Profilers: measure every configuration's stages on a device and write Parquet profiles."""
