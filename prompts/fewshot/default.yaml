# Few-shot examples for stage 2 (segment). Paths are relative to this file.
dataset: default
camera: observation.images.image
examples:
  - episode: 0
    plan: ["grasp the blue cube", "lift the blue cube", "move the blue cube to the green plate", "place the blue cube on the green plate"]
    segments: [[0.0, 2.0], [2.0, 3.0], [3.0, 3.9], [3.9, 5.6]]
  - episode: 1
    plan: ["reach the orange disc", "push the orange disc to the right of the bowl"]
    segments: [[0.0, 2.0], [2.0, 4.3]]
  - episode: 2
    plan: ["grasp the orange disc", "lift the orange disc", "move the orange disc to the box", "place the orange disc in the box"]
    segments: [[0.0, 2.3], [2.3, 3.0], [3.0, 3.6], [3.6, 5.2]]
