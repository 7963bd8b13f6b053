"""Model registry, model families and the configuration catalog."""

from models import efficientdet as efficientdet  # registers the EfficientDet variants
from models.catalog import Catalog, CatalogError, Codec, Configuration, Service, load_catalog
from models.registry import create_model, get_model_config, list_models, register_model

__all__ = [
    "Catalog",
    "CatalogError",
    "Codec",
    "Configuration",
    "Service",
    "create_model",
    "get_model_config",
    "list_models",
    "load_catalog",
    "register_model",
]
