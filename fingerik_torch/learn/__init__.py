"""The paper's learner (Secs 3-4): the MLP of eqs 6-11, its hand-derived gradients (eqs 15-22),
the adaptive learning rate of Appendix 7.1, online inverse kinematics and the Table 2 trajectories."""
