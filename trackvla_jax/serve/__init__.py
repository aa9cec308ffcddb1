"""A websocket policy server for TrackVLA++ and a light client, on an openpi-compatible wire format.

`wire` (msgpack with numpy arrays) and `client` import only numpy, msgpack and websockets, so a robot can
use the client without JAX; `request` validates what arrives; `engine` batches connections' steps through
one compiled, vmapped `policy.policy_step`; `server` is the asyncio websocket front.
Nothing is imported here, so ``import trackvla_jax.serve.client`` stays light.
"""
