"""Data: BVH in and out, real two-person loaders, the windowed dataset."""
