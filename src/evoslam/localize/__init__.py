"""Localisation on a saved map: global (HOM, the thesis' hybrid, or AMCL's MCL), tracking,
and recovery after a kidnapping (:class:`Localizer`; ``evoslam localize``)."""

from evoslam.localize.localizer import Localizer, localize_settings

__all__ = ["Localizer", "localize_settings"]
