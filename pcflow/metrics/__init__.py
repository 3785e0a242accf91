"""Video-prediction metrics in pure torch: images (``image``), flow
(``flow``), statistics (``stats``) and learned features from local
weights (``features``).

Most of a tabletop scene is static, so the image and flow metrics also come
restricted to what moves: ``moving_region`` with ``masked_psnr`` /
``masked_ssim``, and ``FlowErrors`` (moving-point EPE beside the
zero-flow EPE).
"""

from pcflow.metrics.features import FeatureMetricPaths, FeatureMetrics
from pcflow.metrics.flow import MOVING_THRESHOLD_M, FlowErrors, flow_epe
from pcflow.metrics.image import MOVING_COLOR_THRESHOLD, PSNR_CAP_DB, masked_psnr, masked_ssim, moving_region, psnr, ssim
from pcflow.metrics.stats import frechet_distance, pearson_r

__all__ = ["MOVING_COLOR_THRESHOLD", "MOVING_THRESHOLD_M", "PSNR_CAP_DB", "FeatureMetricPaths", "FeatureMetrics",
           "FlowErrors", "flow_epe", "frechet_distance", "masked_psnr", "masked_ssim", "moving_region", "pearson_r",
           "psnr", "ssim"]
