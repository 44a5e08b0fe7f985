"""ROS 2 over Zenoh: the CDR codec of a few standard messages (:mod:`.cdr`), their type hashes
(:mod:`.typehash`), rmw_zenoh's key expressions, liveliness tokens and attachments
(:mod:`.rmw_zenoh`), the NED/FRD → ENU/FLU conversion (:mod:`.enu`) and a thin publisher on a
Zenoh session (:mod:`.node`). Only :mod:`.node` does I/O."""
