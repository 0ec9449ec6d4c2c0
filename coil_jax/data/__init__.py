"""Scripted data collection with hindsight correspondence labels, and the sharded dataset (schema v2).

`coil_jax.data.dataset` (reader/writer) imports only numpy, so the trainer can read data without MJX.
"""
from coil_jax.data.dataset import SCHEMA_VERSION, Dataset, DatasetError, ShardWriter  # noqa: F401
