"""Deploying a trained policy: an inference server, a robot-side control loop, and the safety between them.

The server's side, bottom up:

* :mod:`~course_lib.deploy.protocol` -- versioned messages, numpy arrays as raw bytes (never pickle).
* :mod:`~course_lib.deploy.policies` -- what is served: a LeRobot checkpoint, a VLA run, a dummy.
* :mod:`~course_lib.deploy.listening` -- where a server listens and who may reach it (socket owner, token).
* :mod:`~course_lib.deploy.admission` -- what it lets in under load: connections, the model's line, log lines.
* :mod:`~course_lib.deploy.service` -- what it answers, and every check, whatever the transport.
* :mod:`~course_lib.deploy.server` / :mod:`~course_lib.deploy.grpc_transport` -- the course's own sockets
  (and ``python -m course_lib.deploy.server``) / the same messages over gRPC.
* :mod:`~course_lib.deploy.client` -- the robot's side of the connection.

The robot's side:

* :mod:`~course_lib.deploy.robots` -- the arms a loop drives (simulated, LeRobot) and the clocks it keeps.
* :mod:`~course_lib.deploy.chunking` -- overlapping action chunks aggregated, EMA smoothing.
* :mod:`~course_lib.deploy.workspace` / :mod:`~course_lib.deploy.safety` -- keep-out boxes, forward
  kinematics, contact force / limits, velocity, workspace, NaN guard, watchdog, emergency stop.
* :mod:`~course_lib.deploy.inference_thread` / :mod:`~course_lib.deploy.robot_client` -- requests that never
  block a tick / the 30 Hz control loop; :mod:`~course_lib.deploy.ros2_node` runs the same under ROS 2.
* :mod:`~course_lib.deploy.trace` / :mod:`~course_lib.deploy.episode_log` -- what a run records and the
  numbers read from it / deployed episodes as a LeRobotDataset.
* :mod:`~course_lib.deploy.estop` -- a notebook button and Ctrl-C as emergency stops.

Around them, for notebook 06: :mod:`~course_lib.deploy.server_process` (the server as a child process),
:mod:`~course_lib.deploy.fakes` (slow and faulty policies, a client without a server),
:mod:`~course_lib.deploy.session` (the lessons' recipes) and :mod:`~course_lib.deploy.speedups`.
The modules import one another without a circle, lazy imports counted (``tests/test_deploy_imports.py``).

Nothing is imported here: import the module you need.
"""
