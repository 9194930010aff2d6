"""Datasets: readers for every upload format, chunks, normalisation."""

from .archive import unpack
from .batch import Keys
from .chunks import Chunks, Frames, make_chunks
from .errors import DatasetError, Stopped
from .normalize import Normalizer, RunningStats
from .readers import Description, open_batches, read_chunks, read_frames, scan
from .writers import write_lerobot, write_parquet, write_zarr, zip_folder

__all__ = [
    "Chunks", "Frames", "make_chunks", "DatasetError", "Normalizer", "RunningStats", "Description", "Keys",
    "open_batches", "read_chunks", "read_frames", "scan", "Stopped", "unpack", "write_lerobot", "write_parquet",
    "write_zarr", "zip_folder",
]
