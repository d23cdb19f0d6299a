"""Emulated onboard computer (OBC) of the EMA-AFC actuator: plant, driver, sensors, controllers."""
