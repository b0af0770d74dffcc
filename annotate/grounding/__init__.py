"""Grounding and masks: the subtask's target object found on keyframes (Grounding DINO, or YOLO-World as an
optional extra), its SAM2.1 mask carried through the subtask's frames, and token masks on the student grid.

```
models.py    checkpoint folders checked and loaded strictly (hub id or folder), shared by the two wrappers
detect.py    the detectors and `load_detector`
segment.py   SAM2.1 (box -> mask, video tracking) and `load_segmenter`
instances.py which hit is the subtask's instance
track.py     one subtask on one camera: keyframe detection, tracking, re-detection (`GroundingConfig`)
step.py      `GroundingStep`: every subtask and camera of an episode, masks -> token masks
tiny.py      the `tiny` preset (`build_tiny`): real architectures, random weights (and the real-size
             configs, random weights, for the benchmarks)
tensors.py   frames to the model's device once per batch (uint8); masks' area, box and RLE there
```
"""
