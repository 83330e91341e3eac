"""The CAN layer: message database, codec, end-to-end protection, transports, hub, bus load, logging.

Modules (each states its own contracts):

* ``bus.dbc``        where config/press.dbc lives, ``load_database()``, attribute accessors
* ``bus.codec``      hot-path pack/unpack generated from the DBC (raw ints), checked encode/decode
* ``bus.e2e``        CRC8 SAE-J1850 + alive counter: ``Protector``, ``Checker``, state machine
* ``bus.transport``  ``open_bus()`` / ``add_bus_arguments()`` / ``bus_from_args()`` (python-can config)
* ``bus.socketcand_protocol``  the socketcand raw-mode protocol: handshake, send/frame lines, stream scanner
* ``bus.hub``        the loopback socketcand hub server (``press hub``)
* ``bus.wire``       the hub's classic-CAN wire emulation (arbitration, transmission times)
* ``bus.socketcand`` the lean python-can client (interface ``press_socketcand``)
* ``bus.busload``    bus load and worst-case response times (``press busload``)
* ``bus.recorder``   logging with python-can writers (``press record``) and log -> CSV (``press decode``)
* ``bus.inject``     fault injection (a package: schema, plan, faulty_bus, cli): ``FaultyBus`` around any bus (drop, duplicate, delay, reorder,
                     corrupt, DLC, foreign frames, spoofing, silence), plans from YAML or the command line
* ``bus.peer``       verifying exchange and echo nodes (acceptance test, benchmarks, link checks)
* ``bus.config``     config/bus.yaml schema
* ``bus.cli``        the ``press`` subcommands above
"""
