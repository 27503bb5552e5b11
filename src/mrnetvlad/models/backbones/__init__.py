"""Backbones: the encoders MR-NetVLAD aggregates (one file each, registered by name)."""

from mrnetvlad.models.backbones.base import (
    Backbone,
    backbone_class,
    backbone_names,
    build_backbone,
    register_backbone,
)

__all__ = ["Backbone", "backbone_class", "backbone_names", "build_backbone", "register_backbone"]
