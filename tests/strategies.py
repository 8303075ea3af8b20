"""Hypothesis strategies shared by the protocol tests."""

from hypothesis import strategies as st

from thmas_hil.protocol.frames import (
    Emcy,
    FaultCode,
    Frame,
    Gain,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    SdoRequest,
    SdoResponse,
    State,
    Sync,
    TopologyCode,
)

f32 = st.floats(-1e6, 1e6, width=32)
counter12 = st.integers(0, 4095)
alive = st.integers(0, 15)


def frames(n_modules: int) -> st.SearchStrategy[Frame]:
    """Any valid frame of a system of ``n_modules`` modules, edge values included."""
    module = st.integers(1, n_modules)
    return st.one_of(
        st.builds(
            Sync, segment=st.integers(0, 3), k=counter12, active_mask=st.integers(0, 2**40 - 1)
        ),
        st.builds(Nmt, command=st.sampled_from(NmtCommand), node=st.integers(0, 127)),
        st.builds(Safe, target=st.integers(0, n_modules)),
        st.builds(
            Reference, x_l=f32, m=st.integers(0, 255), sigma=st.integers(1, 512), alive=alive
        ),
        st.builds(
            Gain,
            k_fb=st.floats(0, 1e6, width=32),
            n_followers=st.integers(1, 512),
            topology=st.sampled_from(TopologyCode),
            quantised=st.booleans(),
            alive=alive,
        ),
        st.builds(
            Emcy,
            module=module,
            error_code=st.sampled_from(FaultCode),
            error_register=st.integers(0, 255),
            nmt_state=st.sampled_from(NmtState),
            k=counter12,
            alive=alive,
        ),
        st.builds(
            Heartbeat,
            module=module,
            state=st.sampled_from([s for s in NmtState if s != NmtState.SAFE]),
        ),
        *(
            st.builds(
                sdo,
                module=module,
                command=st.integers(0, 255),
                index=st.integers(0, 0xFFFF),
                subindex=st.integers(0, 255),
                data=st.integers(0, 2**32 - 1),
            )
            for sdo in (SdoRequest, SdoResponse)
        ),
        st.builds(
            State,
            module=module,
            x=f32,
            k=counter12,
            n_applied=st.integers(-1, 1),
            operational=st.booleans(),
            safe=st.booleans(),
            fault=st.booleans(),
            alive=alive,
        ),
    )
