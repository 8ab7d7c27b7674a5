"""The robot bridge: a rosbridge v2 server for the simulated PR2 or a real robot, grasp capture and upload."""
