"""covrl simulator: the coverage world and the server that exposes it over the covrl protocol.

Run one with ``covrl sim serve --listen tcp/127.0.0.1:7447`` (or ``python -m covrl.sim_server serve``).
"""
