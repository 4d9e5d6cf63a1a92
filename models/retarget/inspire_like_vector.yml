# Retargeting config in dex-retargeting's format for the bundled inspire_like (6 independent of 12 joints).
# urdf_path is relative to urdf_dir (default: the bundled models). scaling_factor: the robot's
# palm to middle fingertip, stretched, over a human hand's wrist to middle fingertip (0.18 m).
retargeting:
  type: vector
  urdf_path: inspire_like.urdf
  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["thumb_yaw", "thumb_pitch", "index_proximal", "middle_proximal", "ring_proximal", "little_proximal"]

  # vectors from the palm to the fingertips
  target_origin_link_names: ["palm", "palm", "palm", "palm", "palm"]
  target_task_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip"]
  target_link_human_indices: [[0, 0, 0, 0, 0], [4, 8, 12, 16, 20]]
  scaling_factor: 1.29

  huber_delta: 0.02
  normal_delta: 0.004
  # teleoperation: a light output filter (1 = none)
  low_pass_alpha: 0.2
