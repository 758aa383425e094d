"""Broken: the point-to-plane gradient without the factor 2 of the square."""
from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: point_to_plane_loss_grad halved"


def point_to_plane_loss_grad(pc1, pred, pc2, normals2, mask=None, anchor="pred", gt=None):
    return 0.5 * _ref.point_to_plane_loss_grad(pc1, pred, pc2, normals2, mask, anchor, gt)
