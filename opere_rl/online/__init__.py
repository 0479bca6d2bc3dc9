"""Online adaptation: :class:`OnlineTDAdapter` (TD(0) on a copy of an offline value module), guarded by a
:class:`ValueBand` of plausible values; :func:`pick_online_setting` chooses its setting on validation data."""

from opere_rl.online.adapter import OnlineTDAdapter
from opere_rl.online.guard import ValueBand
from opere_rl.online.selection import NO_ADAPTATION, pick_online_setting

__all__ = ["NO_ADAPTATION", "OnlineTDAdapter", "ValueBand", "pick_online_setting"]
