"""One module per node process (world, camera, controller, leader, recorder): thin shells on a bus."""
