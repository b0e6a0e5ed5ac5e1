"""Bad input, tried live: what the companion and the SITL do with malformed, extreme and hostile traffic.

:func:`bad_inputs` flies the companion (NN-2, a hold) against an in-process SITL in real time and, while it
flies, sends on real loopback UDP:

- a **flood** on each port (the companion's vehicle and ground-station ports, the SITL's port): random
  bytes, valid packets cut at random points, packets with a good CRC and an unknown message id, packets
  with a bad CRC, and oversized datagrams;
- **fuzzed messages** of every type each side handles (:data:`GCS_TYPES`, :data:`VEHICLE_TYPES`,
  :data:`SITL_TYPES`), whose fields are drawn from the type's bounds, NaN, +-inf, +-1e38, subnormals,
  random bytes for char arrays and random target ids;
- **mission uploads** and **parameter sets** that must be refused (NaN or absurd coordinates,
  unsupported commands, sequence gaps, a count beyond the limit; unknown names, out-of-range and
  non-finite values);

and loads mutated copies of the config and model files. It counts what was tried (datagrams, messages,
uploads, files), the crashes (a thread that died, an exception that escaped a loop, a handler that raised
instead of answering (caught by the loop's safety net, but counted), a loader that raised anything but
ConfigError / ValueError or did not name the file, a side that stopped answering, a tick that stalled
under the flood) and the bad commands (a thrust command the SITL received that was not finite or, as a
force, beyond the thrust limits: the SITL's handlers are wrapped in-process to see them, and those from
the companion are also checked on the wire: PWM within 1100..1900 us, MANUAL_CONTROL within its ranges).
``wrong_answers``: refusals answered with the wrong code (or not at all).

How packets with extreme fields are built: pymavlink's encoders pack with ``struct`` and reject some
values at pack time, and its message objects normalise others, so :func:`build_packet` packs the
payload itself with the message class's own wire layout (``unpacker``: fields in wire order, arrays
flattened, char arrays as bytes) and frames it with ``MAVLink_message._pack`` and the class's
``crc_extra``: a MAVLink 2 packet with a valid CRC that carries exactly the field bits chosen. Every
value a field's wire type can hold can be sent this way (a float32 field carries NaN, inf, 1e38 and
subnormals; values beyond float32 cannot exist on the wire).

Modules: wire (packets, random fields, the flood's datagrams), rig (the SITL and the companion, their
handlers watched), probes (flood, fuzz, the refused uploads, parameters and commands), run
(:func:`bad_inputs`), files (the mutated config and model files). Every name is importable from here.
"""

from companion.bench.bad_inputs.files import (
    MUTATIONS,
    NOT_PARSABLE,
    OUT_OF_RANGE,
    WRONG_TYPES,
    config_files,
    dump_toml,
    file_cases,
    key_paths,
    load_problem,
    misspelt,
    mutate,
    parse_file,
    write_tree,
)
from companion.bench.bad_inputs.probes import (
    SITL_FUZZ_PARAMS,
    GcsProbe,
    answers,
    command_cases,
    flood,
    flood_packets,
    fuzz,
    gcs_hints,
    mission_param_cases,
    sitl_hints,
    udp_socket,
)
from companion.bench.bad_inputs.rig import (
    HOLD_MISSION,
    LiveRig,
    ThrustCheck,
    Watch,
)
from companion.bench.bad_inputs.run import (
    bad_inputs,
)
from companion.bench.bad_inputs.wire import (
    DOUBLE_EXTREMES,
    FLOAT_EXTREMES,
    FLOOD_KINDS,
    FLT_MAX,
    GCS_COMMANDS,
    GCS_TYPES,
    INT_BOUNDS,
    MISSION_RESULTS,
    SITL_COMMANDS,
    SITL_TYPES,
    VEHICLE_TYPES,
    build_packet,
    flood_datagram,
    frame,
    hints_for,
    message_class,
    payload,
    random_message,
    random_value,
    wire_fields,
)

__all__ = [
    "DOUBLE_EXTREMES", "FLOAT_EXTREMES", "FLOOD_KINDS", "FLT_MAX", "GCS_COMMANDS", "GCS_TYPES", "GcsProbe",
    "HOLD_MISSION", "INT_BOUNDS", "LiveRig", "MISSION_RESULTS", "MUTATIONS", "NOT_PARSABLE", "OUT_OF_RANGE",
    "SITL_COMMANDS", "SITL_FUZZ_PARAMS", "SITL_TYPES", "ThrustCheck", "VEHICLE_TYPES", "WRONG_TYPES", "Watch",
    "answers", "bad_inputs", "build_packet", "command_cases", "config_files", "dump_toml", "file_cases", "flood",
    "flood_datagram", "flood_packets", "frame", "fuzz", "gcs_hints", "hints_for", "key_paths", "load_problem",
    "message_class", "mission_param_cases", "misspelt", "mutate", "parse_file", "payload", "random_message",
    "random_value", "sitl_hints", "udp_socket", "wire_fields", "write_tree",
]
