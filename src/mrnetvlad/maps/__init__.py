"""Place maps: a directory holding a model, descriptors, a faiss index and SQLite metadata.

Describe a map's images once (``mrnetvlad map build``), then query it and add to it for hours,
from the command line or the service (:mod:`mrnetvlad.service`). A query always uses the map's
own model; writes are one at a time and atomic (``docs/maps.md``).
"""

from mrnetvlad.maps.build import create_map, merge_maps
from mrnetvlad.maps.features import read_feature_file
from mrnetvlad.maps.map import Map, open_map
from mrnetvlad.maps.verify import map_info, verify_map

__all__ = ["Map", "create_map", "map_info", "merge_maps", "open_map", "read_feature_file", "verify_map"]
