"""ROS 2 nodes of controllers: MGC, LC, PCC reporter, cyber link (thin: they call the library)."""
