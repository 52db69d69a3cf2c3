"""Monocular video input: frames (PyAV or image folders), MediaPipe face landmarks, and the
correspondence between MediaPipe's points and a face model.

The heavy libraries (``av``, ``mediapipe``) are imported inside the functions that need
them, so ``import facefit`` stays fast and works without the ``[video]`` extra; a missing
extra is reported as one line saying how to install it. The fitting itself lives in
:mod:`facefit.fitting.video`.
"""

from __future__ import annotations

__all__ = ["VIDEO_EXTRA_HINT"]

#: What to install when ``av`` or ``mediapipe`` is missing.
VIDEO_EXTRA_HINT = 'pip install "facefit[video]"'
