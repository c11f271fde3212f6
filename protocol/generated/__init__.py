"""pymavlink mavgen output for the project dialect (``protocol/dialect/oat.xml``): do not edit.

Regenerate with (see docs/protocol.md)::

    python -m pymavlink.tools.mavgen --lang=Python3 --wire-protocol=2.0 \\
        --output=protocol/generated/oat.py protocol/dialect/oat.xml
"""
