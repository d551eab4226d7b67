// DSO's energy rule, shared by the factor kernels that keep it (photometric.wgsl's MERGE and
// geometric.wgsl), prepended by the host. Each kernel declares `e_lin` and `trial` (read_write, one
// value per sample) and `state` (read: step_control.wgsl's summary).

// Sample s's accepted energy, or -1 when it is outside the level's set, which is the samples valid
// at the level's first system (state[3] == 0). When step control kept the last step
// (state[2] == 1), the energies that step wrote to `trial` first become the accepted ones.
fn accepted_energy(s: u32, valid_now: bool) -> f32 {
    var lin = e_lin[s];
    if (state[2] == 1.0) {
        lin = trial[s];
        e_lin[s] = lin;
    }
    if (state[3] == 0.0) {
        return select(-1.0, 0.0, valid_now);
    }
    return lin;
}
