# Link session timers and bounds (pipeline/link/session.py LinkConfig). Seconds.
heartbeat_s: 0.5        # (float) heartbeat period on an established connection
peer_timeout_s: 15.0    # (float) close a connection silent this long; must exceed the round trip (2 x 5 s) + heartbeat
max_age_s: 30.0         # (float) freshness bound: records transmitted longer ago are dropped; > the largest one-way delay
max_skew_s: 1.0         # (float) records stamped further in the future are dropped (clock skew between the ends)
reconnect_min_s: 0.1    # (float) first reconnect delay after a failure; doubles per failure
reconnect_max_s: 2.0    # (float) ... up to this
max_pending: 4096       # (int) unacknowledged commands the operator may hold before send_surgeme refuses
