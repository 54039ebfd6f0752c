"""Bridges from the service's keys to other worlds: ROS 2 (rmw_zenoh), MCAP recordings, the browser view.

Each speaks the service's protocol (:mod:`cds_service.service.protocol`) on one side;
none of them is needed to run the loop.
"""
