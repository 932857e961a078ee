"""A simulated LP-19 machine on the CAN bus: valves, cylinders, position sensors, scripted operators.

    machine    hydraulic machine: true valve sections, pump limit, rod velocity lag, end stops, pose
    valves     the valve controller's setpoint contract (timeout -> neutral, failsafe, bad frames counted)
    sensors    rod position sensors: noise, rolling counter, CRC-sealed frames
    operators  scripted operators on the BJM1 joystick (approach, manual baseline, idle)
    faults     fault injection over the outgoing frames, by schedule
    openloop   operator -> spools without a gateway, for offline checks
    node       SimNode: all of the above as one CAN node, stepped by its caller
    scenarios  ready-made nodes for the CLI and the bench
    __main__   python -m sim: the real-time runner on a python-can bus
"""
