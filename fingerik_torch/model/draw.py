"""``draw_hand`` moved to ``fingerik_torch.draw``; this name is kept for old imports."""

from ..draw import draw_hand, poses_between_limits

__all__ = ["draw_hand", "poses_between_limits"]
