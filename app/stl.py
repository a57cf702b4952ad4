"""Server-side check of `stl` timing properties: the formula parses in RTAMT's syntax over its named signals.

RTAMT parses it where RTAMT installs; on Python 3.13, where it does not, the bridge's reader of the same syntax
(veriros_bridge.stl_syntax, tested against RTAMT) does.

The robot bridge evaluates the formula (veriros_bridge, clients/ros_bridge); the CA only refuses what could never be
monitored, so a certificate never carries a formula its robot cannot check.
"""

from __future__ import annotations

import logging
import re

from app.errors import InvalidInput

SIGNAL_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
SIGNAL_SOURCE = re.compile(r"^/[^:\s]+:[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*|\[\d+\])*$")


def check_stl(formula: str, signals: dict[str, str], where: str) -> None:
    """Raise InvalidInput (naming `where`.stl or `where`.signals) unless `formula` parses over `signals`."""
    for name, source in signals.items():
        if not SIGNAL_NAME.match(name):
            raise InvalidInput(f"signal name {name!r} is not an identifier", field=f"{where}.signals")
        if not SIGNAL_SOURCE.match(source):
            raise InvalidInput(f"signal {name!r}: source {source!r} must be 'topic:field.path' "
                               "(e.g. '/odom:twist.twist.linear.x')", field=f"{where}.signals")
    try:
        import rtamt  # imported lazily: antlr start-up is not free
    except ImportError:  # RTAMT 0.4 does not install on Python 3.13 (its ANTLR 4.7 runtime imports typing.io)
        _check_without_rtamt(formula, signals, where)
        return
    spec = rtamt.StlDiscreteTimeSpecification()
    for name in signals:
        spec.declare_var(name, "float")
    spec.spec = formula
    rtamt_log = logging.getLogger()
    level = rtamt_log.level
    rtamt_log.setLevel(logging.ERROR)      # rtamt warns on the root logger about undeclared names
    try:
        spec.parse()
    except KeyError as exc:
        raise InvalidInput(f"formula uses {exc.args[0]!r}, which is not one of its signals "
                           f"({', '.join(sorted(signals)) or 'none'})", field=f"{where}.stl") from None
    except Exception as exc:  # noqa: BLE001 - rtamt raises plain Exceptions (RTAMTException) on syntax errors
        text = str(exc).replace("RTAMT Exception: ", "").splitlines()[0][:300]
        raise InvalidInput(f"formula does not parse: {text}", field=f"{where}.stl") from None
    finally:
        rtamt_log.setLevel(level)


def _check_without_rtamt(formula: str, signals: dict[str, str], where: str) -> None:
    """The same check with the bridge's reader of RTAMT's syntax (veriros_bridge.stl_syntax)."""
    try:
        from veriros_bridge.errors import StlError
        from veriros_bridge.stl_syntax import parse, variables
    except ImportError:
        raise InvalidInput("stl properties need RTAMT or the veriros-bridge package, and this CA has neither "
                           "(RTAMT does not install on Python 3.13: install ./clients/ros_bridge beside the CA)",
                           field=f"{where}.stl") from None
    try:
        names = variables(parse(formula))
    except StlError as exc:
        raise InvalidInput(exc.message, field=f"{where}.stl") from None
    unknown = sorted(names - set(signals))
    if unknown:
        raise InvalidInput(f"formula uses {unknown[0]!r}, which is not one of its signals "
                           f"({', '.join(sorted(signals)) or 'none'})", field=f"{where}.stl")
