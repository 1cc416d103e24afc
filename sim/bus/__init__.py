"""The bus: every message defined once (:mod:`~sim.bus.messages`), the decoding boundary and drop
accounting (:mod:`~sim.bus.boundary`), the robot's command bounds (:mod:`~sim.bus.limits`), zenoh
sessions (:mod:`~sim.bus.transport`) and the ROS 2 wire (:mod:`~sim.bus.ros2` messages in CDR,
:mod:`~sim.bus.rmw_zenoh` keys, tokens and attachments). Nothing here imports the world."""
