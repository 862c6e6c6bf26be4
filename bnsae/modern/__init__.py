"""Modern grasp detectors on BN-SAE's protocol: GR-ConvNet (Kumra et al., IROS 2020) and
GG-CNN (Morrison et al., RSS 2018), written from their papers (docs/modern.md).

Flow: :mod:`.settings` (the papers' numbers, the CPU budget, the CI shrink) ->
:mod:`.nets` (the networks and their losses) -> :mod:`.targets` (the four maps drawn from
Cornell positives) -> :mod:`.pipeline` (hole filling, the two crop protocols, inputs) ->
:mod:`.decode` (grasps at the quality map's local maxima) -> :mod:`.train` (training with a
validation curve) -> :mod:`.evaluate` (k-fold detection with the rectangle metric, cached).
"""
from .decode import decode_grasps, local_maxima
from .evaluate import detect_grasps, modern_detection
from .nets import GGCNN, METHODS, GRConvNet, build_net, map_loss
from .pipeline import CROPS, prepare_image
from .settings import ModernConfig, modern_config
from .targets import decode_angle, encode_angle, grasp_maps
from .train import train_net

__all__ = ["CROPS", "GGCNN", "GRConvNet", "METHODS", "ModernConfig", "build_net", "decode_angle",
           "decode_grasps", "detect_grasps", "encode_angle", "grasp_maps", "local_maxima", "map_loss",
           "modern_config", "modern_detection", "prepare_image", "train_net"]
