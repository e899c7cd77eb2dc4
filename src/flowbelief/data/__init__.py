"""Trajectories and the learning tasks built on them.

``hdf5`` (trajectory datasets and their HDF5 files), ``tasks`` (context/target pairs,
batches, the standardizer), ``blocks`` (task data read from a file block by block),
``importers`` and ``tables`` (your own trajectories from CSV or Parquet).
"""
