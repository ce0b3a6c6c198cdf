"""Small shared utilities (atomic writes, video and image writing)."""

from rlaif.utils.io import atomic_dir, atomic_write_bytes, atomic_write_text
from rlaif.utils.video import contact_sheet, write_video, write_png

__all__ = ["atomic_dir", "atomic_write_bytes", "atomic_write_text", "contact_sheet", "write_video", "write_png"]
