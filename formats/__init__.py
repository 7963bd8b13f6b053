"""File formats of the toolkit: the lowest layer (stdlib, numpy and pyarrow only).

Every artifact the toolkit writes or reads (profiles, configuration and accuracy tables,
bundles) has its schema, reader and writer here, so producers and consumers share one rule.
"""
