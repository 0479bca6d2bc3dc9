"""Online adaptation: :class:`OnlineTDAdapter` (TD(0) on a copy of an offline value module), guarded by a
:class:`ValueBand` of plausible values."""

from opere_rl.online.adapter import OnlineTDAdapter
from opere_rl.online.guard import ValueBand

__all__ = ["OnlineTDAdapter", "ValueBand"]
