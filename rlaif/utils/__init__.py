"""Small shared utilities (video and image writing)."""

from rlaif.utils.video import contact_sheet, write_mp4, write_png

__all__ = ["contact_sheet", "write_mp4", "write_png"]
