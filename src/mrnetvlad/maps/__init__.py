"""Place maps: a directory holding a model, descriptors, a faiss index and SQLite metadata.

Describe a map's images once (``mrnetvlad map build``), then query it and add to it for hours,
from the command line or the service (:mod:`mrnetvlad.service`). A query always uses the map's
own model; writes are one at a time and atomic (``docs/maps.md``). A map may store patch
descriptors for re-ranking (:mod:`mrnetvlad.maps.patches`) and match a stream of frames by
sequences (:mod:`mrnetvlad.maps.sequence`).
"""

from mrnetvlad.maps.build import create_map, merge_maps
from mrnetvlad.maps.features import read_feature_file
from mrnetvlad.maps.map import Map, open_map
from mrnetvlad.maps.patches import add_with_patches, has_patches
from mrnetvlad.maps.sequence import SequenceSettings, sequence_match
from mrnetvlad.maps.verify import map_info, verify_map

__all__ = ["Map", "SequenceSettings", "add_with_patches", "create_map", "has_patches", "map_info", "merge_maps",
           "open_map", "read_feature_file", "sequence_match", "verify_map"]
