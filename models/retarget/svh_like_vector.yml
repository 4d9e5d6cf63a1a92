# Retargeting config in dex-retargeting's format for the bundled svh_like (9 independent of 20 joints).
# urdf_path is relative to urdf_dir (default: the bundled models). scaling_factor: the robot's
# base_link to middle fingertip, stretched, over a human hand's wrist to middle fingertip (0.18 m).
retargeting:
  type: vector
  urdf_path: svh_like.urdf
  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["thumb_opposition", "thumb_flexion", "index_mcp", "index_pip", "middle_mcp", "middle_pip", "ring_mcp", "finger_spread", "little_mcp"]

  # vectors from the base_link to the fingertips and to the DIP-level links
  target_origin_link_names: ["base_link", "base_link", "base_link", "base_link", "base_link", "base_link", "base_link", "base_link", "base_link", "base_link"]
  target_task_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip", "thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal"]
  target_link_human_indices: [[0, 0, 0, 0, 0, 0, 0, 0, 0, 0], [4, 8, 12, 16, 20, 3, 7, 11, 15, 19]]
  scaling_factor: 1.2

  huber_delta: 0.02
  normal_delta: 0.004
  # teleoperation: a light output filter (1 = none)
  low_pass_alpha: 0.2
