//! Keyframe types: intrinsics scaling, rigid poses, keyframe validation errors.

use codemapping::keyframe::{GrayImage, Intrinsics, Keyframe, Observation, Pose};
use codemapping::Error;
use glam::{DMat4, DQuat, DVec3};

fn k320() -> Intrinsics {
    Intrinsics::new(258.65, 258.25, 159.05, 127.4, 320, 240).unwrap()
}

fn message(e: Error) -> String {
    e.to_string()
}

#[test]
fn intrinsics_validate_rejects_bad_values() {
    for (fx, fy) in [(0.0, 1.0), (-1.0, 1.0), (f64::NAN, 1.0), (1.0, f64::INFINITY)] {
        let e = message(Intrinsics::new(fx, fy, 0.0, 0.0, 10, 10).unwrap_err());
        assert!(e.contains("focal lengths must be finite and > 0"), "fx {fx} fy {fy}: {e}");
    }
    assert!(message(Intrinsics::new(1.0, 1.0, f64::NAN, 0.0, 10, 10).unwrap_err()).contains("principal point"));
    let e = Intrinsics::new(1.0, 1.0, 0.0, 0.0, 0, 10).unwrap_err();
    assert!(message(e).contains("size"));
}

#[test]
fn scaled_to_half_matches_pyramid_rule() {
    // The shared 320x240 copy's camera.txt is the fr1 calibration halved this way.
    let full = Intrinsics::new(517.3, 516.5, 318.6, 255.3, 640, 480).unwrap();
    let half = full.scaled_to(320, 240).unwrap();
    let k = k320();
    assert!((half.fx - k.fx).abs() < 1e-9 && (half.fy - k.fy).abs() < 1e-9);
    assert!((half.cx - k.cx).abs() < 1e-9 && (half.cy - k.cy).abs() < 1e-9);
    let h2 = full.half().unwrap();
    assert!((h2.cx - (318.6 - 0.5) / 2.0).abs() < 1e-12);
    assert_eq!(full.pyramid_level(1).unwrap(), h2);
    let l2 = full.pyramid_level(2).unwrap();
    assert_eq!((l2.width, l2.height), (160, 120));
    assert!((l2.cx - ((318.6 - 0.5) / 2.0 - 0.5) / 2.0).abs() < 1e-12);
}

#[test]
fn scaled_to_maps_pixel_edges() {
    // A 3D point projects to u at 320x240 and to (u + 0.5) * s - 0.5 at 256x192.
    let k = k320();
    let k2 = k.scaled_to(256, 192).unwrap();
    let p = DVec3::new(0.3, -0.2, 1.7);
    let a = k.project(p).unwrap();
    let b = k2.project(p).unwrap();
    assert!((b.x - ((a.x + 0.5) * 0.8 - 0.5)).abs() < 1e-9);
    assert!((b.y - ((a.y + 0.5) * 0.8 - 0.5)).abs() < 1e-9);
    let back = k.backproject(a.x, a.y, 1.7);
    assert!((back - p).length() < 1e-12);
}

#[test]
fn pose_from_matrix_and_quaternion_agree() {
    let q = DQuat::from_axis_angle(DVec3::new(1.0, 2.0, -0.5).normalize(), 0.7);
    let t = DVec3::new(1.0, -2.0, 0.5);
    let a = Pose::from_quat_translation(q, t).unwrap();
    let b = Pose::from_matrix(&DMat4::from_rotation_translation(q, t)).unwrap();
    assert!(a.rotation().angle_between(b.rotation()) < 1e-9);
    assert!((a.translation() - b.translation()).length() < 1e-12);
    let c = Pose::from_row_major(&a.to_row_major()).unwrap();
    assert!(a.rotation_angle_deg(&c) < 1e-6);
    // Unnormalised quaternions are normalised.
    let d = Pose::from_quat_translation(q * 3.0, t).unwrap();
    assert!((d.rotation().length() - 1.0).abs() < 1e-12);
    // Inverse and relative transform.
    let id = a.compose(&a.inverse());
    assert!(id.translation().length() < 1e-12 && id.rotation_angle_deg(&Pose::IDENTITY) < 1e-6);
    let b2 = Pose::from_quat_translation(DQuat::from_rotation_y(0.3), DVec3::new(0.1, 0.0, 0.0)).unwrap();
    let t_ji = Pose::relative(&a, &b2);
    let x = DVec3::new(0.2, 0.3, 2.0);
    let via_world = b2.inverse().transform_point(a.transform_point(x));
    assert!((t_ji.transform_point(x) - via_world).length() < 1e-12);
}

#[test]
fn pose_rejects_non_rigid_matrices() {
    let scaled = DMat4::from_scale(DVec3::splat(1.1));
    assert!(message(Pose::from_matrix(&scaled).unwrap_err()).contains("orthonormal"));
    let reflection = DMat4::from_scale(DVec3::new(1.0, 1.0, -1.0));
    assert!(message(Pose::from_matrix(&reflection).unwrap_err()).contains("determinant"));
    let mut nan = DMat4::IDENTITY;
    nan.w_axis.x = f64::NAN;
    assert!(message(Pose::from_matrix(&nan).unwrap_err()).contains("NaN or infinite entries"));
    let mut projective = DMat4::IDENTITY;
    projective.x_axis.w = 0.5;
    assert!(message(Pose::from_matrix(&projective).unwrap_err()).contains("bottom row"));
    let zero = DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0);
    assert!(message(Pose::from_quat_translation(zero, DVec3::ZERO).unwrap_err()).contains("zero length"));
    let nan_t = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(f64::NAN, 0.0, 0.0)).unwrap_err();
    assert!(message(nan_t).contains("NaN or infinite values"));
    // Small numerical error is accepted.
    let mut almost = DMat4::IDENTITY;
    almost.x_axis.x = 1.0 + 1e-6;
    assert!(Pose::from_matrix(&almost).is_ok());
}

#[test]
fn pose_interpolation_is_lerp_and_slerp() {
    let a = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let b = Pose::from_quat_translation(DQuat::from_rotation_z(1.0), DVec3::new(2.0, 0.0, 0.0)).unwrap();
    let m = a.interpolate(&b, 0.25);
    assert!((m.translation() - DVec3::new(0.5, 0.0, 0.0)).length() < 1e-12);
    assert!((m.rotation_angle_deg(&a) - 0.25_f64.to_degrees()).abs() < 1e-9);
    // Opposite-sign quaternion (same rotation) takes the short way.
    let b_neg = Pose::from_quat_translation(-DQuat::from_rotation_z(1.0), DVec3::new(2.0, 0.0, 0.0)).unwrap();
    let m2 = a.interpolate(&b_neg, 0.25);
    assert!(m2.rotation_angle_deg(&m) < 1e-9);
}

fn good_keyframe() -> Keyframe {
    let k = Intrinsics::new(100.0, 100.0, 15.5, 11.5, 32, 24).unwrap();
    Keyframe {
        id: 7,
        timestamp: 1.0,
        intrinsics: k,
        pose: Pose::IDENTITY,
        gray: GrayImage::filled(32, 24, 0.5),
        observations: vec![Observation { u: 3.0, v: 4.0, depth_z: 1.5, reprojection_error_px: 1.0, landmark_id: 1 }],
        covisibility: vec![(3, 10)],
    }
}

#[test]
fn keyframe_validate_accepts_good_and_names_each_fault() {
    good_keyframe().validate().unwrap();

    let mut kf = good_keyframe();
    kf.gray = GrayImage::filled(30, 24, 0.5);
    let m = message(kf.validate().unwrap_err());
    assert!(m.contains("keyframe 7") && m.contains("30x24") && m.contains("32x24"), "{m}");

    let mut kf = good_keyframe();
    kf.gray.data.pop();
    assert!(message(kf.validate().unwrap_err()).contains("needs 768 values"));

    for bad in [f32::NAN, f32::INFINITY, -1.0, 0.0] {
        let mut kf = good_keyframe();
        kf.observations[0].depth_z = bad;
        let m = message(kf.validate().unwrap_err());
        assert!(m.contains("depth_z") && m.contains("observation 0"), "{m}");
    }

    let mut kf = good_keyframe();
    kf.observations[0].u = 31.6;
    assert!(message(kf.validate().unwrap_err()).contains("outside"));
    let mut kf = good_keyframe();
    kf.observations[0].v = -0.6;
    assert!(message(kf.validate().unwrap_err()).contains("outside"));
    let mut kf = good_keyframe();
    kf.observations[0].u = f32::NAN;
    assert!(message(kf.validate().unwrap_err()).contains("not finite"));

    let mut kf = good_keyframe();
    kf.observations[0].reprojection_error_px = -1.0;
    assert!(message(kf.validate().unwrap_err()).contains("reprojection_error_px"));

    let mut kf = good_keyframe();
    kf.intrinsics.fx = 0.0;
    assert!(message(kf.validate().unwrap_err()).contains("focal"));

    let mut kf = good_keyframe();
    kf.gray.data[5] = 1.5;
    assert!(message(kf.validate().unwrap_err()).contains("[0, 1]"));

    let mut kf = good_keyframe();
    kf.covisibility.push((7, 1));
    assert!(message(kf.validate().unwrap_err()).contains("itself"));
}

#[test]
fn keyframe_rejects_non_rigid_pose_input() {
    // Poses come only from validating constructors; a non-rigid matrix is caught there with a clear error.
    let shear = DMat4::from_cols_array(&[1.0, 0.0, 0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let e = Pose::from_matrix(&shear).unwrap_err();
    assert!(matches!(e, Error::Invalid { .. }));
    assert!(message(e).contains("not orthonormal"));
}
