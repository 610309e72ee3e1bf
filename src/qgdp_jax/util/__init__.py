"""Helpers shared by every layer: device meshes (``devices``) and atomic writes (``files``)."""
