"""Our clean-room MASt3R network (spec-mast3r-model.md): model, loading, preprocessing, backend.

The official weights are non-commercial (CC BY-NC-SA 4.0) and never ship with this package;
:func:`load_model` reads them from a path the user supplies (``sonar-mast3r checkpoint fetch``
downloads them on an online machine).
"""

from sonar_mast3r.models.mast3r.backend import Mast3rBackend
from sonar_mast3r.models.mast3r.checkpoint import convert_checkpoint, read_checkpoint
from sonar_mast3r.models.mast3r.config import Mast3rConfig
from sonar_mast3r.models.mast3r.heads import HeadOutput
from sonar_mast3r.models.mast3r.model import (
    EncoderOutput,
    Mast3rNet,
    SymmetricPrediction,
    load_model,
)
from sonar_mast3r.models.mast3r.preprocess import (
    PreparedImage,
    adjust_intrinsics,
    load_image,
    prepare_image,
)

__all__ = [
    "EncoderOutput",
    "HeadOutput",
    "Mast3rBackend",
    "Mast3rConfig",
    "Mast3rNet",
    "PreparedImage",
    "SymmetricPrediction",
    "adjust_intrinsics",
    "convert_checkpoint",
    "load_image",
    "load_model",
    "prepare_image",
    "read_checkpoint",
]
