"""`vtol-companion px4-setup`: check (and with --apply set) the PX4 parameters the px4 profile depends on."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

NAME = "px4-setup"
HELP = "read the PX4 parameters the px4 output profile needs, print what differs; --apply sets them (disarmed)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", metavar="URL", required=True, help="udpin:/udpout:/tcp:HOST:PORT or /dev/DEV,BAUD")
    p.add_argument("--apply", action="store_true", help="set what differs (PARAM_SET, each echo verified)")
    p.add_argument("--airframe", default="f450-x", metavar="F", help="airframe (its rotor count; default f450-x)")
    p.add_argument(
        "--sitl", action="store_true",
        help="accepted and ignored: SITL and hardware get the same parameters (Motor 1..n on the spare outputs "
        "n+1..2n always: the hand-back needs them; on hardware leave those outputs unconnected)",
    )  # fmt: skip
    p.add_argument("--no-rc", action="store_true", help="allow arming without RC (COM_RC_IN_MODE 4)")
    p.add_argument("--record", metavar="FILE", help="setup record to write with --apply (default px4-setup.toml)")
    p.add_argument("--sysid", type=int, default=0, metavar="N", help="vehicle system id (default: from HEARTBEAT)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S", help="wait for the vehicle (default 10 s)")


def _connect(args: argparse.Namespace):
    from vtol_companion.airframe import load_airframe
    from vtol_companion.errors import LinkError
    from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
    from vtol_companion.mavlink.links import open_link

    airframe = load_airframe(args.airframe)
    link = open_link(args.connect)
    adapter = MavlinkAdapter(link, airframe, AdapterConfig(sysid=args.sysid, profile="hil"))
    t_end = time.monotonic() + args.timeout
    while not adapter.identified:
        now = time.monotonic_ns()
        adapter.drain(now)
        adapter.service(now)
        adapter.take_tx()
        if time.monotonic() > t_end:
            adapter.close()
            raise LinkError(f"{args.connect}: no HEARTBEAT from an autopilot within {args.timeout:g} s")
        time.sleep(0.01)
    return airframe, adapter


def run(args: argparse.Namespace) -> int:
    from vtol_companion.errors import LinkError
    from vtol_companion.mavlink.codec import PARAM_TYPE_NAMES
    from vtol_companion.px4_setup import (
        DEFAULT_RECORD,
        OUTPUT_FUNCTION_SETTLE_S,
        ParamChange,
        is_output_function,
        load_record,
        new_record,
        same_value,
        wanted_params,
        write_record,
    )

    airframe, adapter = _connect(args)
    try:
        wanted = wanted_params(airframe.n_rotors, no_rc=args.no_rc)
        current = {w.name: adapter.get_param(w.name, timeout_s=args.timeout) for w in wanted}
        differs = [w for w in wanted if not same_value(current[w.name].value, w.value)]
        print(f"PX4 sysid {adapter.vehicle_sysid} at {args.connect}: {len(wanted)} parameters checked")
        print(f"  {'parameter':<18} {'current':>9} {'wanted':>9}  status   why")
        for w in wanted:
            state = "differs" if w in differs else "ok"
            print(f"  {w.name:<18} {current[w.name].value:>9g} {w.value:>9g}  {state:<8} {w.why}")
        fac = adapter.get_param("THR_MDL_FAC", timeout_s=args.timeout)
        print(
            f"  note: THR_MDL_FAC = {fac.value:g} shapes PX4's own mixer only; the companion's motor curve is "
            f"the airframe's [output] table ({airframe.output.describe()})"
        )
        if not args.apply:
            print("nothing changed" + (" (run with --apply to set what differs)" if differs else ""))
            return 1 if differs else 0
        hb = adapter.vehicle_heartbeat
        if hb is not None and hb.armed:
            raise LinkError("the vehicle is armed: px4-setup --apply changes parameters only while disarmed")
        path = Path(args.record or DEFAULT_RECORD)
        # an earlier record keeps the values from before the first change (a second --apply must not
        # record the companion's own settings as what to restore)
        record = load_record(path) if path.exists() else new_record(adapter.vehicle_sysid, args.connect)
        if record.vehicle_sysid != adapter.vehicle_sysid:
            raise LinkError(
                f"setup record {path} is for sysid {record.vehicle_sysid}, this vehicle is "
                f"{adapter.vehicle_sysid}: give another --record"
            )
        changes, failed = [], []
        for w in differs:
            cur = current[w.name]
            outcome = adapter.set_param(w.name, w.value, cur.param_type, timeout_s=args.timeout)
            print(f"  {outcome.describe()}")
            if outcome.ok:
                type_name = PARAM_TYPE_NAMES[cur.param_type]
                changes.append(ParamChange(w.name, type_name, float(cur.value), float(w.value)))
            else:
                failed.append(w.name)
        if changes:
            write_record(path, record.merged(changes))
            print(f"record of the changes (values before them): {path}")
        if failed:
            raise LinkError(f"not set (no matching PARAM_VALUE echo): {', '.join(failed)}")
        print(f"{len(changes)} parameters set" if changes else "nothing to change")
        if any(is_output_function(c.name) for c in changes):
            print(f"waiting {OUTPUT_FUNCTION_SETTLE_S:g} s: PX4 applies output-function changes a moment later")
            time.sleep(OUTPUT_FUNCTION_SETTLE_S)
        return 0
    finally:
        adapter.close()
