"""Grounding and masks: the subtask's target object found on keyframes (Grounding DINO, or YOLO-World as an
optional extra), its SAM2.1 mask carried through the subtask's frames, and token masks on the student grid.

Entry points: `models.load_detector` / `models.load_segmenter` / `models.build_tiny`, `step.GroundingStep`
(over a `step.GroundingEpisode`), and `token_mask.token_mask` for the pixel -> token rule.
"""
