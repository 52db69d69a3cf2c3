"""MediaPipe's face landmarker (478 points per face), through the legacy
``mediapipe.solutions.face_mesh`` graph of ``mediapipe==0.10.14``.

That wheel carries the face detector and the face-mesh (with attention) ``.tflite`` models,
so detection runs offline; newer MediaPipe releases need a downloaded ``.task`` file.
``pip install "facefit[video]"`` installs it.

The graph tracks: the face detector runs on the first frame and whenever the landmark
model's face-presence score falls below ``min_tracking_confidence``, otherwise the previous
frame's landmarks place the next crop. :class:`FaceLandmarker` also exposes the detector's
score on the frames where it ran, and :meth:`FaceLandmarker.reset` forces a fresh
detection (used when a fit says the landmarks went astray).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
import time
import warnings

import numpy as np

from facefit.errors import FacefitError
from facefit.video import VIDEO_EXTRA_HINT

log = logging.getLogger(__name__)

#: Points per face: the 468 face-mesh vertices and 10 iris points.
N_POINTS = 478
#: Serialised ``NormalizedLandmark`` of the face mesh: tag+length, then x, y, z as tagged
#: float32 fields (5 + 5 + 5 bytes).
_LANDMARK_BYTES = 17
_FLOAT_BYTES = np.array([3, 4, 5, 6, 8, 9, 10, 11, 13, 14, 15, 16])


@dataclasses.dataclass
class Detection:
    """The landmarks of one frame.

    Attributes
    ----------
    points : (478, 3) float64
        ``x, y`` in pixels (origin at the image's top-left corner, ``y`` down), ``z``
        MediaPipe's relative depth in the same pixel scale (smaller is nearer).
    score : float or None
        The face detector's score when it ran on this frame; ``None`` on frames that were
        tracked from the previous one (their face-presence score passed
        ``min_tracking_confidence``).
    """

    points: np.ndarray
    score: float | None


@contextlib.contextmanager
def native_stderr_silenced():
    """Send file descriptor 2 to /dev/null for a moment: MediaPipe's C++ (TFLite, absl)
    writes its start-up notes ("Created TensorFlow Lite XNNPACK delegate", "Feedback
    manager requires ...") there, past Python's logging, whenever it builds the graph and
    runs it the first time (again after a reset). Anything else written to stderr in that
    moment is lost too, so keep it short."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def import_mediapipe():
    """``mediapipe``, or a one-line :class:`FacefitError` naming the extra to install."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import mediapipe  # noqa: F401
            from mediapipe.python.solution_base import SolutionBase
            from mediapipe.python.solutions import face_mesh
    except ImportError:
        raise FacefitError("face landmarks need MediaPipe, which is not installed: "
                           f"{VIDEO_EXTRA_HINT}") from None
    return SolutionBase, face_mesh


def _landmark_array(landmark_list) -> np.ndarray:
    """``(478, 3)`` normalised coordinates of a ``NormalizedLandmarkList``.

    Decoded from its serialised bytes in one numpy view when they have the face mesh's
    fixed layout (x, y, z set, nothing else), else field by field.
    """
    raw = np.frombuffer(landmark_list.SerializeToString(), np.uint8)
    if raw.size == N_POINTS * _LANDMARK_BYTES:
        rows = raw.reshape(N_POINTS, _LANDMARK_BYTES)
        if (np.all(rows[:, 0] == 0x0A) and np.all(rows[:, 1] == 15)
                and np.all(rows[:, [2, 7, 12]] == [0x0D, 0x15, 0x1D])):
            return rows[:, _FLOAT_BYTES].copy().view("<f4").reshape(N_POINTS, 3).astype(
                np.float64)
    return np.array([(p.x, p.y, p.z) for p in landmark_list.landmark], dtype=np.float64)


class FaceLandmarker:
    """MediaPipe face mesh for one face per frame of a video.

    Parameters
    ----------
    min_detection_confidence : float
        The face detector's score needed to start a track.
    min_tracking_confidence : float
        The landmark model's face-presence score needed to keep tracking; below it the
        detector runs again on the next frame.

    Attributes
    ----------
    seconds : float
        Time spent inside MediaPipe so far.
    calls : int
    """

    def __init__(self, *, min_detection_confidence: float = 0.5,
                 min_tracking_confidence: float = 0.5):
        SolutionBase, face_mesh = import_mediapipe()
        prefix = "facedetectionshortrangecpu__facedetectionshortrange__facedetection__"
        with warnings.catch_warnings(), native_stderr_silenced():
            warnings.simplefilter("ignore")
            self._graph = SolutionBase(
                binary_graph_path=face_mesh._BINARYPB_FILE_PATH,
                side_inputs={"num_faces": 1, "with_attention": True,
                             "use_prev_landmarks": True},
                calculator_params={
                    prefix + "TensorsToDetectionsCalculator.min_score_thresh":
                        float(min_detection_confidence),
                    "facelandmarkcpu__ThresholdingCalculator.threshold":
                        float(min_tracking_confidence),
                },
                outputs=["multi_face_landmarks", "face_detections"])
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, rgb: np.ndarray) -> Detection | None:
        """Landmarks of the face in ``rgb (H, W, 3) uint8``, or ``None`` without a face."""
        height, width = rgb.shape[:2]
        t0 = time.perf_counter()
        # the first run prints the C++ start-up notes; later ones print nothing
        quiet = native_stderr_silenced() if self.calls == 0 else contextlib.nullcontext()
        with warnings.catch_warnings(), quiet:
            warnings.simplefilter("ignore")
            result = self._graph.process(np.ascontiguousarray(rgb))
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        faces = result.multi_face_landmarks
        if not faces:
            return None
        points = _landmark_array(faces[0]) * [width, height, width]
        score = None
        if result.face_detections:
            score = float(result.face_detections[0].score[0])
        return Detection(points, score)

    def reset(self) -> None:
        """Forget the track: the next frame starts with the face detector."""
        self._graph.reset()

    def close(self) -> None:
        self._graph.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
