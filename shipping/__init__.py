"""Signed shipping of bundles to vehicles: a TUF repository and the vehicle's fetch/install."""
