"""Small shared utilities (video and image writing)."""

from rlaif.utils.video import contact_sheet, write_video, write_png

__all__ = ["contact_sheet", "write_video", "write_png"]
