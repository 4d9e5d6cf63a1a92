# Retargeting config in dex-retargeting's format for the bundled ability_like (6 independent of 10 joints, a 2-joint thumb).
# urdf_path is relative to urdf_dir (default: the bundled models). scaling_factor: the robot's
# palm to middle fingertip, stretched, over a human hand's wrist to middle fingertip (0.18 m).
retargeting:
  type: DexPilot
  urdf_path: ability_like.urdf
  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["thumb_q1", "thumb_q2", "index_q1", "middle_q1", "ring_q1", "little_q1"]

  # thumb first; the vectors are every fingertip pair and the wrist to every fingertip
  wrist_link_name: "palm"
  finger_tip_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip"]
  scaling_factor: 0.95

  # a thumb-finger pair closer than project_dist is closed until it opens past escape_dist
  project_dist: 0.03
  escape_dist: 0.05
  normal_delta: 0.004
  low_pass_alpha: 0.2
