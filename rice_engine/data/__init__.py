"""Datasets: our frame format, loaders for real datasets, synthetic scenes, perturbations."""

from .frame_format import list_frames, read_frame, write_frame

__all__ = ["read_frame", "write_frame", "list_frames"]
