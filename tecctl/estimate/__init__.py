"""Hidden-node estimation: grey-box identification of the three-node model (:mod:`.greybox`) and
Kalman estimators over it (:mod:`.kalman`)."""

from tecctl.estimate.greybox import GreyBoxResult, identify

__all__ = ["GreyBoxResult", "identify"]
