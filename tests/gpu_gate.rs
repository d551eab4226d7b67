//! Dispatch gates (`gpu::gate`): the gate check against its reference, and gated dispatches that
//! run while the flag is clear and run no workgroup once it is set.

mod common;

use codemapping::gpu::gate::gate_check_ref;
use codemapping::gpu::{record_gate_check, DispatchGate, Shape, Tensor};
use common::{ctx, Rng};

/// Records `counts.len()` gated fills of `target` (with 1.0), each with its workgroup counts.
fn gated_fills(rec: &mut codemapping::gpu::Recorder, target: &Tensor, counts: &[[u32; 3]]) {
    let ctx = ctx();
    let kernel = ctx
        .specialised_kernel("fill", "main", codemapping::gpu::Constants { values: &[("LEN", 1), ("VALUE_BITS", 1.0f32.to_bits())], typed: &[] }, || {
            include_str!("../wgsl/common/fill.wgsl").to_string()
        })
        .unwrap();
    for &c in counts {
        rec.dispatch(&kernel, &[target], c).unwrap();
    }
}

#[test]
fn the_gate_check_matches_its_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("the_gate_check_matches_its_reference");
    for flag in [0.0f32, 1.0, -2.5] {
        let slots = 1 + (rng.next_u64() % 40) as usize;
        let counts: Vec<[u32; 3]> = (0..slots).map(|_| [1 + (rng.next_u64() % 7) as u32, 1 + (rng.next_u64() % 3) as u32, 1]).collect();
        let capacity = slots as u32 + (rng.next_u64() % 5) as u32;
        let state = Tensor::upload(ctx, Shape::new(1, 1, 1, 4), &[0.0, 0.0, flag, 0.0]).unwrap();
        let target = Tensor::empty(ctx, Shape::new(1, 1, 1, 1));
        let mut rec = ctx.recorder("gate test");
        rec.open_gate(DispatchGate::new(ctx, capacity).unwrap()).unwrap();
        // The check first, so that it alone restores the poisoned active half below.
        record_gate_check(ctx, &mut rec, &state, 2).unwrap();
        gated_fills(&mut rec, &target, &counts);
        let slots_t = rec.gate_slots().unwrap();
        rec.close_gate().unwrap();
        let poison: Vec<f32> = (0..3 * capacity as usize).map(|_| f32::from_bits(0xDEAD_BEEF)).collect();
        slots_t.write_prefix(ctx, &poison).unwrap();
        rec.submit();
        let words: Vec<u32> = slots_t.download(ctx).unwrap().iter().map(|v| v.to_bits()).collect();
        let (active, nominal) = words.split_at(3 * capacity as usize);
        let mut want_nominal: Vec<u32> = counts.iter().flatten().copied().collect();
        want_nominal.resize(3 * capacity as usize, 0);
        assert_eq!(nominal, &want_nominal[..], "nominal half (flag {flag})");
        assert_eq!(active, &gate_check_ref(&want_nominal, flag)[..], "active half after the check (flag {flag})");
    }
}

#[test]
fn a_set_flag_stops_the_gated_dispatches_after_the_check() {
    let ctx = ctx();
    for (flag, want) in [(0.0f32, 1.0f32), (1.0, 3.0)] {
        let state = Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &[flag]).unwrap();
        let before = Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &[3.0]).unwrap();
        let after = Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &[3.0]).unwrap();
        let mut rec = ctx.recorder("gate test");
        rec.open_gate(DispatchGate::new(ctx, 4).unwrap()).unwrap();
        gated_fills(&mut rec, &before, &[[1, 1, 1]]);
        record_gate_check(ctx, &mut rec, &state, 0).unwrap();
        gated_fills(&mut rec, &after, &[[1, 1, 1]]);
        rec.submit();
        assert_eq!(before.download(ctx).unwrap(), vec![1.0], "a gated dispatch before the check runs (flag {flag})");
        assert_eq!(after.download(ctx).unwrap(), vec![want], "the gated dispatch after the check (flag {flag})");
    }
}

#[test]
fn dispatches_beyond_the_capacity_run_ungated_and_a_closed_gate_gates_nothing() {
    let ctx = ctx();
    let state = Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &[1.0]).unwrap();
    let [gated, overflow, closed] = [0, 1, 2].map(|_| Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &[3.0]).unwrap());
    let mut rec = ctx.recorder("gate test");
    rec.open_gate(DispatchGate::new(ctx, 1).unwrap()).unwrap();
    record_gate_check(ctx, &mut rec, &state, 0).unwrap();
    gated_fills(&mut rec, &gated, &[[1, 1, 1]]);
    gated_fills(&mut rec, &overflow, &[[1, 1, 1]]);
    rec.close_gate().unwrap();
    gated_fills(&mut rec, &closed, &[[1, 1, 1]]);
    rec.submit();
    assert_eq!(gated.download(ctx).unwrap(), vec![3.0], "the gated dispatch is stopped");
    assert_eq!(overflow.download(ctx).unwrap(), vec![1.0], "past the capacity, dispatches are direct");
    assert_eq!(closed.download(ctx).unwrap(), vec![1.0], "after close_gate, dispatches are direct");
}

#[test]
fn gate_misuse_is_an_error() {
    let ctx = ctx();
    let state = Tensor::upload(ctx, Shape::new(1, 1, 1, 2), &[0.0, 0.0]).unwrap();
    let mut rec = ctx.recorder("gate test");
    let err = record_gate_check(ctx, &mut rec, &state, 0).unwrap_err().to_string();
    assert!(err.contains("no gate is open"), "{err}");
    assert!(DispatchGate::new(ctx, 0).err().unwrap().to_string().contains("capacity must be at least 1"));
    rec.open_gate(DispatchGate::new(ctx, 2).unwrap()).unwrap();
    let err = rec.open_gate(DispatchGate::new(ctx, 2).unwrap()).unwrap_err().to_string();
    assert!(err.contains("already open"), "{err}");
    let err = record_gate_check(ctx, &mut rec, &state, 2).unwrap_err().to_string();
    assert!(err.contains("index 2 in a state of 2 values"), "{err}");
}
