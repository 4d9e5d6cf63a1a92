# Retargeting config in dex-retargeting's format for the bundled svh_like (9 independent of 20 joints).
# urdf_path is relative to urdf_dir (default: the bundled models). scaling_factor: the robot's
# base_link to middle fingertip, stretched, over a human hand's wrist to middle fingertip (0.18 m).
retargeting:
  type: DexPilot
  urdf_path: svh_like.urdf
  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["thumb_opposition", "thumb_flexion", "index_mcp", "index_pip", "middle_mcp", "middle_pip", "ring_mcp", "finger_spread", "little_mcp"]

  # thumb first; the vectors are every fingertip pair and the wrist to every fingertip
  wrist_link_name: "base_link"
  finger_tip_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip"]
  scaling_factor: 1.2

  # a thumb-finger pair closer than project_dist is closed until it opens past escape_dist
  project_dist: 0.03
  escape_dist: 0.05
  normal_delta: 0.004
  low_pass_alpha: 0.2
