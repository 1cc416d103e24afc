"""The simulated world: PyBullet physics and the Panda, its controllers, the scripted teacher, the tasks
and the pushes. Nothing here knows about a transport: the node (:mod:`sim.node`) puts it on the bus."""
