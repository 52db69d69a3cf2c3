"""Animation: expression curves in, glTF morph-target rigs and mesh sequences out.

::

    from facefit.animation import read_curves, map_curves_to_model, write_gltf
    curves = read_curves("take.csv", fps=60)          # Live Link Face or coefficients.csv
    mapped = map_curves_to_model(curves, model)        # names matched across spellings
    write_gltf(model, mapped.weights, mapped.times, "take.glb")
"""

from facefit.animation.curves import (
    ExpressionCurves,
    MappedCurves,
    map_curves_to_model,
    read_curves,
)
from facefit.animation.gltf import GltfResult, write_gltf
from facefit.animation.names import (
    ARKIT_NAMES,
    ICT_NAMES,
    LIVE_LINK_NAMES,
    LIVE_LINK_POSE_NAMES,
    NameMap,
    name_key,
    name_map,
    to_arkit,
    to_ict,
    to_live_link,
)
from facefit.animation.retarget import RetargetResult, retarget
from facefit.animation.sequences import SequenceResult, write_mesh_sequence

__all__ = [
    "ARKIT_NAMES",
    "ICT_NAMES",
    "LIVE_LINK_NAMES",
    "LIVE_LINK_POSE_NAMES",
    "ExpressionCurves",
    "GltfResult",
    "MappedCurves",
    "NameMap",
    "RetargetResult",
    "SequenceResult",
    "map_curves_to_model",
    "name_key",
    "name_map",
    "read_curves",
    "retarget",
    "to_arkit",
    "to_ict",
    "to_live_link",
    "write_gltf",
    "write_mesh_sequence",
]
