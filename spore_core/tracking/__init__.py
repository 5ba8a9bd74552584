"""Tracking between detections: refine each object from its last refined pose, detect loss, re-initialise by id.

Middleware-free; the node and ``spore replay`` run it as a stage of :class:`spore_ros.pipeline.RefinePipeline`.

- :mod:`spore_core.tracking.state`: the settings, the per-object state machine (tracking / lost /
  reinitialised) and one track.
- :mod:`spore_core.tracking.motion`: the scene's motion from the tracked objects' poses.
- :mod:`spore_core.tracking.identity`: detections that put an id at another tracked object's place.
- :mod:`spore_core.tracking.masks`: masks rendered from the tracks' poses, for frames without a detection.
- :mod:`spore_core.tracking.tracker`: the tracks of one camera stream: the frame to refine from an observation,
  the tracks advanced on its result, late detections.
- :mod:`spore_core.tracking.stage`: the pipeline's tracking stage around the tracker: the backend of each frame,
  the observations kept for late detections, lost objects in the frame's result, the counters.
"""
