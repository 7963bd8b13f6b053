"""Model registry, model and task families, and the configuration catalog.

Importing this registers the families (light: no torch until a model is built)."""

from models import efficientdet as efficientdet  # registers the EfficientDet variants
from models import motion as motion  # registers MotionCNN and MTR
from models import tasks as tasks  # registers the task families (detection, motion)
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
