//! The shipped description and its loader: the figures of arm-7dof.md arrive in the model, errors
//! name the file, the line and the key, and the left arm derived from the description agrees with
//! the exact mirror of the model.

mod common;

use armdyn::{ArmModel, ArmsFile, DescriptionError};
use common::{arms, workspace_file};
use nalgebra::Vector3;
use std::path::Path;

fn shipped_src() -> String {
    std::fs::read_to_string(workspace_file("config/arms.toml")).unwrap()
}

fn parse(src: &str) -> Result<ArmsFile, DescriptionError> {
    ArmsFile::parse(Path::new("arms.toml"), src)
}

/// 1-based line of the `n`-th (0-based) line containing `needle`, after the `skip`-th `[[right.joint]]`.
fn line_of(src: &str, header: &str, index: usize, key: &str) -> usize {
    let mut seen = 0;
    let mut in_block = false;
    for (n, l) in src.lines().enumerate() {
        if l.trim() == header {
            in_block = seen == index;
            seen += 1;
            continue;
        }
        if in_block && l.trim_start().starts_with(key) {
            return n + 1;
        }
    }
    panic!("{key} not found in {header}[{index}]");
}

/// `src` with the first occurrence of `from` after the `index`-th `header` replaced by `to`.
fn edit(src: &str, header: &str, index: usize, from: &str, to: &str) -> String {
    let mut at = 0;
    for _ in 0..=index {
        at += src[at..].find(header).expect("header") + header.len();
    }
    let i = at + src[at..].find(from).expect("text in block");
    format!("{}{}{}", &src[..i], to, &src[i + from.len()..])
}

#[test]
fn the_shipped_description_carries_the_urdf_figures() {
    let file = ArmsFile::load(&workspace_file("config/arms.toml")).unwrap();
    assert!((file.right.total_mass_kg() - 13.48701).abs() < 1e-9);
    let a = arms();
    for arm in [&a.right, &a.left] {
        assert!((arm.total_mass_kg() - 13.48701).abs() < 1e-9);
        assert!(
            (arm.mounted().mass_kg - 2.367).abs() < 1e-12,
            "RArm0 is fixed to the body"
        );
        assert_eq!(arm.limits.upper_rad[3], 2.2689);
        assert_eq!(arm.limits.lower_rad[1], 0.0);
        assert!(arm.limits.effort_nm.iter().all(|e| *e == 30.0));
        assert!(arm.limits.velocity_radps.iter().all(|v| *v == 1.0));
        assert!(arm.friction.viscous_nms_per_rad.iter().all(|v| *v == 0.7));
        assert!(arm.friction.coulomb_nm.iter().all(|v| *v == 0.5));
    }
    let names: Vec<_> = a.right.joint_names().to_vec();
    assert_eq!(
        names,
        ["JRA1", "JRA2", "JRA3", "JRA4", "JRA5", "JRA6", "JRA7"]
    );
    assert_eq!(a.left.joint_names()[0], "JLA1");
    // The shoulder (joint 1 on RArm0's origin) 1.329 m above base_link (the floor), so 1.224 m
    // above the ball centre, and 0.123 m to each side.
    let q = a.right.mid_range();
    let r = a.right.kinematics(&q).pos_m[0];
    let l = a.left.kinematics(&q).pos_m[0];
    assert!(
        (r - Vector3::new(-0.00635, -0.12314, 1.32915 - 0.105)).norm() < 1e-12,
        "{r}"
    );
    assert!(
        (l - Vector3::new(-0.00635, 0.12314, 1.32915 - 0.105)).norm() < 1e-12,
        "{l}"
    );
}

#[test]
fn the_mount_height_moves_the_whole_arm() {
    let src = shipped_src().replace(
        "base_link_above_ball_centre_m = -0.105",
        "base_link_above_ball_centre_m = -0.210",
    );
    let low = parse(&src).unwrap().arms().unwrap();
    let a = arms();
    let q = a.right.mid_range();
    let (k0, k1) = (a.right.kinematics(&q), low.right.kinematics(&q));
    assert!((k1.tool_pos_m - k0.tool_pos_m - Vector3::new(0.0, 0.0, -0.105)).norm() < 1e-12);
    assert!((low.right.mounted().com_m.z - a.right.mounted().com_m.z + 0.105).abs() < 1e-12);
}

#[test]
fn the_left_description_mirrors_into_the_same_arm() {
    let file = ArmsFile::load(&workspace_file("config/arms.toml")).unwrap();
    let left_desc = file.right.mirrored();
    assert_eq!(left_desc.tool_link, "toolL");
    assert!(
        left_desc
            .joints
            .iter()
            .all(|j| j.name.starts_with("JLA") || j.name == "LArm7-toolL")
    );
    let from_desc = ArmModel::new(&left_desc, &file.mount).unwrap();
    let exact = arms().left;
    let mut rng = common::Rng::new(5);
    let mut worst = 0.0f64;
    for _ in 0..50 {
        let q = rng.joints_within_limits(&exact);
        let (a, b) = (from_desc.kinematics(&q), exact.kinematics(&q));
        worst = worst.max((a.tool_pos_m - b.tool_pos_m).norm());
        worst = worst.max((a.tool_rot - b.tool_rot).norm());
        worst = worst.max((from_desc.mass_matrix(&a) - exact.mass_matrix(&b)).norm());
    }
    eprintln!("left arm from the mirrored description vs the exact mirror: {worst:.2e}");
    // The rpy round trip near pitch = pi/2 (gimbal lock) costs digits, not more.
    assert!(worst < 1e-7, "{worst:.3e}");
}

#[test]
fn errors_name_file_line_and_key() {
    let src = shipped_src();
    let j = "[[right.joint]]";
    let l = "[[right.link]]";

    // A misspelt key, reported by serde with its line.
    let bad = edit(&src, j, 3, "lower_rad", "lower_radd");
    let e = parse(&bad).unwrap_err();
    assert_eq!(e.line, Some(line_of(&bad, j, 3, "lower_radd")), "{e}");
    assert_eq!(e.key, "right.joint[3].lower_radd", "{e}");
    assert!(
        e.to_string().starts_with(&format!(
            "arms.toml:{}: right.joint[3].lower_radd: unknown field",
            e.line.unwrap()
        )),
        "{e}"
    );

    // A value of the wrong type.
    let bad = edit(&src, l, 2, "mass_kg = 1.832", "mass_kg = \"heavy\"");
    let e = parse(&bad).unwrap_err();
    assert_eq!(
        (e.line, e.key.as_str()),
        (
            Some(line_of(&bad, l, 2, "mass_kg")),
            "right.link[2].mass_kg"
        ),
        "{e}"
    );

    // Checks after parsing: limits the wrong way round.
    let bad = edit(&src, j, 2, "upper_rad = 1.5708", "upper_rad = -1.6");
    let e = parse(&bad).unwrap_err();
    assert_eq!(
        (e.line, e.key.as_str()),
        (
            Some(line_of(&bad, j, 2, "upper_rad")),
            "right.joint[2].upper_rad"
        ),
        "{e}"
    );
    assert!(e.message.contains("must exceed the lower limit"), "{e}");

    // A negative mass; an impossible inertia.
    let bad = edit(&src, l, 5, "mass_kg = 0.973", "mass_kg = -0.973");
    let e = parse(&bad).unwrap_err();
    assert_eq!(
        (e.line, e.key.as_str()),
        (
            Some(line_of(&bad, l, 5, "mass_kg")),
            "right.link[5].mass_kg"
        ),
        "{e}"
    );
    let bad = edit(&src, l, 1, "zz = 0.00602", "zz = 0.05");
    let e = parse(&bad).unwrap_err();
    assert_eq!(e.key, "right.link[1].inertia_kgm2", "{e}");
    assert!(e.message.contains("not a physical inertia"), "{e}");

    // A revolute joint without its friction: the error points at the joint's header.
    let bad = edit(&src, j, 4, "friction_nm = 0.5\n", "");
    let e = parse(&bad).unwrap_err();
    assert_eq!(e.key, "right.joint[4].friction_nm", "{e}");
    let header = bad
        .lines()
        .enumerate()
        .filter(|(_, l)| l.trim() == j)
        .nth(4)
        .unwrap()
        .0
        + 1;
    assert_eq!(e.line, Some(header), "{e}");

    // A broken chain: a child that is no link.
    let bad = edit(&src, j, 5, "child = \"RArm5\"", "child = \"RArm55\"");
    let e = parse(&bad).unwrap_err();
    assert_eq!(
        (e.line, e.key.as_str()),
        (Some(line_of(&bad, j, 5, "child")), "right.joint[5].child"),
        "{e}"
    );

    // Limits on a fixed joint; an unknown table; a non-finite mount.
    let bad = edit(
        &src,
        j,
        0,
        "kind = \"fixed\"\n",
        "kind = \"fixed\"\nlower_rad = 0.0\n",
    );
    let e = parse(&bad).unwrap_err();
    assert_eq!(e.key, "right.joint[0].lower_rad", "{e}");
    let e = parse(&format!("{src}\n[lefty]\nx = 1\n")).unwrap_err();
    assert!(e.message.contains("unknown field `lefty`"), "{e}");
    let bad = src.replace(
        "base_link_above_ball_centre_m = -0.105",
        "base_link_above_ball_centre_m = nan",
    );
    let e = parse(&bad).unwrap_err();
    assert_eq!(e.key, "mount.base_link_above_ball_centre_m", "{e}");
    assert!(e.line.is_some(), "{e}");

    // A missing file names itself.
    let e = ArmsFile::load(Path::new("/nonexistent/arms.toml")).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("/nonexistent/arms.toml: cannot read"),
        "{e}"
    );
}

#[test]
fn a_chain_with_the_wrong_number_of_joints_is_refused() {
    let src = shipped_src();
    // Make JRA7 fixed: six revolute joints.
    let j = "[[right.joint]]";
    let mut bad = edit(&src, j, 7, "kind = \"revolute\"", "kind = \"fixed\"");
    for key in [
        "lower_rad = -1.5708\n",
        "upper_rad = 1.5708\n",
        "effort_nm = 30.0\n",
        "velocity_radps = 1.0\n",
        "damping_nms_per_rad = 0.7\n",
        "friction_nm = 0.5\n",
    ] {
        bad = edit(&bad, j, 7, key, "");
    }
    let e = parse(&bad).unwrap_err();
    assert!(e.message.contains("6 revolute joints"), "{e}");
}

/// `shoulder_height_m` of the `table` in a shipped robot file.
fn robot_file_shoulder_height_m(rel: &str, table: &str) -> f64 {
    let src = std::fs::read_to_string(workspace_file(rel)).unwrap();
    let doc: toml::Table = src.parse().unwrap();
    doc[table]["shoulder_height_m"].as_float().unwrap()
}

#[test]
fn the_shoulder_height_must_match_the_robot_file() {
    let a = arms();
    assert!((a.shoulder_height_m() - (1.32915 - 0.105)).abs() < 1e-12);
    // Both shipped robot files, the robot's (nominal) and the sim's (truth), and the loader
    // every process uses.
    let nominal = robot_file_shoulder_height_m("config/robot.toml", "robot");
    let truth = robot_file_shoulder_height_m("config/truth/robot.toml", "ballbot");
    a.check_shoulder_height(nominal).unwrap();
    a.check_shoulder_height(truth).unwrap();
    armdyn::load_arms_at(&workspace_file("config/arms.toml"), nominal).unwrap();
    let e = armdyn::load_arms_at(&workspace_file("config/arms.toml"), nominal + 0.1).unwrap_err();
    assert!(
        e.contains("config/arms.toml") && e.contains("shoulder_height_m"),
        "{e}"
    );
    // The robot file's old figure (1.329 m above the ball centre): refused, with both numbers.
    let e = a.check_shoulder_height(1.329).unwrap_err();
    assert!(e.contains("1.2242") && e.contains("1.3290"), "{e}");
    assert!(e.contains("base_link_above_ball_centre_m"), "{e}");
}
