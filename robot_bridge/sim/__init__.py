"""The simulated PR2: a pybullet stand-in robot, its table and objects, served over rosbridge."""
