"""The simulated rig: physics, actuators, amplifiers, DAC, disturbances and Vicon feed."""
