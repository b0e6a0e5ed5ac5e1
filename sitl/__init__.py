"""Software-in-the-loop AUV simulator: plant, disturbances, faults and its MAVLink face."""
