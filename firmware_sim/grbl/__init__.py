"""GRBL 1.1h (gnea/grbl) as the rig's gantry controller, one module a GRBL source file.

- ``config``   config.h: the build options (`Build`) and compile-time sizes
- ``settings`` settings.c/h: named settings, defaults, the ``$n`` table
- ``protocol`` serial.c + protocol.c: realtime bytes, RX buffer, line assembly
- ``system``   system.c/h: states (`State`) and the ``$`` commands
- ``gcode``    gcode.c: parse, check and execute a block
- ``motion``   motion_control.c + jog.c: lines, arcs, dwell, probing, syncs
- ``planner``  planner.c: blocks and their speed profiles
- ``limits``   limits.c: soft and hard limits, the homing cycle
- ``report``   report.c: status codes, alarms, messages, the status report
- ``axes``     the machine it drives (steppers, switches, encoder; not firmware)
- ``gantry``   main.c's loop and the ``sys`` state: the `Gantry` device
"""

from .config import Build
from .gantry import Gantry
from .report import BANNER, Alarm, Status
from .system import State

__all__ = ["Gantry", "Build", "BANNER", "State", "Status", "Alarm"]
