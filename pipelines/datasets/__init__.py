"""The release readers, one subpackage per dataset behind the ``DatasetAdapter`` protocol (``adapter.py``),
with each release's format constants (shared by the sample writers) and the geodetic conversions."""
