"""A real fieldbus drive path: CiA 402 over CANopen (``canopen`` over ``python-can``), never hand-written framing.

* ``transport``: the typed bus specification, the project's own network namespace, the python-can bus;
* ``mapping``: the process-data mapping of the six-axis device and the bus budget (pure);
* ``cia402``: controlword and statusword codes, error codes to ``FaultCode`` (pure);
* ``canopen_drive``: the CiA 402 master drive implementing ``servo_loop.drive.Drive``.

``canopen`` and ``can`` are imported lazily (inside functions), so that ``servo_loop`` imports
without the ``fieldbus`` extra.
"""
