"""Hidden-node estimation: grey-box identification of the three-node model (:mod:`.greybox`) and
Kalman estimators over it (:mod:`.kalman`)."""

from tecctl.estimate.greybox import GreyBoxResult, identify
from tecctl.estimate.kalman import (
    EkfEstimator,
    UkfEstimator,
    evaluate_on_log,
    make_estimator,
    run_estimator,
)

__all__ = ["EkfEstimator", "GreyBoxResult", "UkfEstimator", "evaluate_on_log", "identify",
           "make_estimator", "run_estimator"]
