"""Log readers and writers: formats registry, ROS message decoding, MCAP results writer."""
