"""Object dictionaries of the simulated drives (CiA 402) and I/O node (CiA 401): what each object is, as a
device's EDS would say."""

from __future__ import annotations

from canopen import objectdictionary as cod

from app.control import cia402


def _var(name: str, index: int, sub: int, dtype: int, default: int = 0, access: str = "rw",
         mappable: bool = False) -> cod.ODVariable:
    v = cod.ODVariable(name, index, sub)
    v.data_type, v.default, v.access_type, v.pdo_mappable = dtype, default, access, mappable
    return v


def _record(name: str, index: int, members: list[tuple[str, int, int, int, str]]) -> cod.ODRecord:
    rec = cod.ODRecord(name, index)
    for mname, sub, dtype, default, access in members:
        rec.add_member(_var(mname, index, sub, dtype, default, access))
    return rec


def _communication_od(node_id: int, device_type: int, rpdo1: list[int], tpdo1: list[int],
                      pdos: int = 4) -> cod.ObjectDictionary:
    """What CiA 301 asks of every node, with default PDO 1s (`rpdo1`, `tpdo1`: mapping entries) the master
    must replace: a drive as shipped does not talk CSP. `pdos` of each direction (a drive may have fewer than
    four); every TPDO's COB-ID has bit 30 set (no RTR), as real drives have it."""
    d = cod.ObjectDictionary()
    d.add_object(_var("Device type", 0x1000, 0, cod.UNSIGNED32, device_type, "ro"))
    d.add_object(_var("Error register", 0x1001, 0, cod.UNSIGNED8, 0, "ro"))
    d.add_object(_var("Communication cycle period", 0x1006, 0, cod.UNSIGNED32))
    d.add_object(_record("Consumer heartbeat time", 0x1016, [("Number", 0, cod.UNSIGNED8, 1, "ro"),
                                                              ("Consumer 1", 1, cod.UNSIGNED32, 0, "rw")]))
    d.add_object(_var("Producer heartbeat time", 0x1017, 0, cod.UNSIGNED16))
    for k in range(pdos):
        for comm, base, default_map in ((0x1400, 0x200, rpdo1), (0x1800, 0x180, tpdo1)):
            cob = base + 0x100 * k + node_id + (0 if k == 0 else 0x8000_0000) + (0x4000_0000 if comm == 0x1800 else 0)
            d.add_object(_record(f"PDO {comm + k:04X} communication", comm + k, [
                ("Highest sub-index", 0, cod.UNSIGNED8, 2, "ro"), ("COB-ID", 1, cod.UNSIGNED32, cob, "rw"),
                ("Transmission type", 2, cod.UNSIGNED8, 255, "rw")]))
            entries = default_map if k == 0 else []
            members = [("Number of entries", 0, cod.UNSIGNED8, len(entries), "rw")]
            members += [(f"Entry {i}", i, cod.UNSIGNED32, entries[i - 1] if i <= len(entries) else 0, "rw")
                        for i in range(1, 9)]
            d.add_object(_record(f"PDO {comm + 0x200 + k:04X} mapping", comm + 0x200 + k, members))
    return d


def drive_od(node_id: int, pdos: int = 4) -> cod.ObjectDictionary:
    """The simulated drive's object dictionary (also exportable as its EDS with canopen.export_od)."""
    d = _communication_od(node_id, 0x0002_0000 | cia402.DEVICE_PROFILE,
                          rpdo1=[0x6040_0010], tpdo1=[0x6041_0010], pdos=pdos)
    for name, index, dtype, access, mappable in (
            ("Error code", 0x603F, cod.UNSIGNED16, "ro", True),
            ("Abort connection option code", cia402.ABORT_CONNECTION, cod.INTEGER16, "rw", False),
            ("Controlword", cia402.CONTROLWORD, cod.UNSIGNED16, "rw", True),
            ("Statusword", cia402.STATUSWORD, cod.UNSIGNED16, "ro", True),
            ("Quick stop option code", cia402.QUICK_STOP_OPTION, cod.INTEGER16, "rw", False),
            ("Modes of operation", cia402.MODES_OF_OPERATION, cod.INTEGER8, "rw", True),
            ("Modes of operation display", cia402.MODES_DISPLAY, cod.INTEGER8, "ro", True),
            ("Position actual value", cia402.POSITION_ACTUAL, cod.INTEGER32, "ro", True),
            ("Following error window", cia402.FOLLOWING_ERROR_WINDOW, cod.UNSIGNED32, "rw", False),
            ("Target position", cia402.TARGET_POSITION, cod.INTEGER32, "rw", True),
            ("Quick stop deceleration", cia402.QUICK_STOP_DECELERATION, cod.UNSIGNED32, "rw", False)):
        d.add_object(_var(name, index, 0, dtype, 0, access, mappable))
    d.add_object(_record("Software position limit", cia402.SOFTWARE_LIMITS, [
        ("Highest sub-index", 0, cod.UNSIGNED8, 2, "ro"), ("Min position limit", 1, cod.INTEGER32, -(2**31), "rw"),
        ("Max position limit", 2, cod.INTEGER32, 2**31 - 1, "rw")]))
    d.add_object(_record("Interpolation time period", cia402.INTERPOLATION_PERIOD, [
        ("Highest sub-index", 0, cod.UNSIGNED8, 2, "ro"), ("Value", 1, cod.UNSIGNED8, 1, "rw"),
        ("Index", 2, cod.INTEGER8, -3, "rw")]))
    return d


def io_od(node_id: int) -> cod.ObjectDictionary:
    d = _communication_od(node_id, 0x0003_0000 | 401, rpdo1=[0x6200_0108], tpdo1=[0x6000_0108])
    for name, index, access, default in (("Read input 8-bit", 0x6000, "ro", 0), ("Write output 8-bit", 0x6200, "rw", 0),
                                         ("Error mode output 8-bit", 0x6206, "rw", 0xFF),
                                         ("Error value output 8-bit", 0x6207, "rw", 0)):
        rec = cod.ODRecord(name, index)
        rec.add_member(_var("Number", index, 0, cod.UNSIGNED8, 1, "ro"))
        rec.add_member(_var("Byte 1", index, 1, cod.UNSIGNED8, default, access, mappable=index in (0x6000, 0x6200)))
        d.add_object(rec)
    return d
