"""gpv_pose_core: GPV-Pose network, geometry, sampling, losses, data, training and evaluation.

Depends on torch and numpy only; it never imports ROS.
"""

from gpv_pose_core.categories import CATEGORIES, Category, category_by_id, category_by_name

__all__ = ["CATEGORIES", "Category", "category_by_id", "category_by_name"]
__version__ = "0.1.0"
