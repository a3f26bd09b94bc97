"""The simulation: scenario files, the camera env, actions, the expert, one episode of driving."""
