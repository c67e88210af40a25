"""Map update: log-level fusion of frame detections, the change report, and the updated AV2 map."""
