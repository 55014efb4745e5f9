"""The baselines of the ConViTac paper's Tables I and II, one file each (see BASELINES.md).

Self-supervised (pretrain, freeze, linear probe): :mod:`vt_cmc`, :mod:`ssvtp`, :mod:`mvitac`.
Supervised end to end: :mod:`stam` (touch only), :mod:`vtfsa`, :mod:`calandra`.
"""

from convitac.models.baselines import calandra, mvitac, ssvtp, stam, vt_cmc, vtfsa  # noqa: F401
from convitac.models.baselines.common import Baseline, DualEncoder, ResNetTrunk

BASELINES = ("vt_cmc", "ssvtp", "mvitac", "stam", "vtfsa", "calandra")
SSL_BASELINES = ("vt_cmc", "ssvtp", "mvitac")

__all__ = ["BASELINES", "SSL_BASELINES", "Baseline", "DualEncoder", "ResNetTrunk", "base_name"]


def base_name(model_name: str) -> str | None:
    """The baseline a registered name belongs to (``test_vt_cmc`` -> ``vt_cmc``), else None."""
    name = model_name.removeprefix("test_").removesuffix("_micro")
    return name if name in BASELINES else None
