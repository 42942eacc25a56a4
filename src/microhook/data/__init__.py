"""Data: the versioned HDF5 episode format, training datasets and the feature cache."""
