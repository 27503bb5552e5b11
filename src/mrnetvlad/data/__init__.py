"""Dataset readers (one per format), the named registry and safe image loading."""

from mrnetvlad.data.dataset import Dataset

__all__ = ["Dataset"]
