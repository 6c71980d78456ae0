//! The arm's reach where it holds a handle: for a hand a given distance ahead of the shoulder
//! (x in {A}) and to the side (half a handle spacing), the lowest handle height above the floor
//! that position IK reaches within the joint limits, from 200 seeded starts. The multibody plant
//! refuses a chair whose handles are out of reach; the overlay's stance
//! (`config/overlays/multibody-arms.toml`) is chosen from this table.
//!
//! `cargo run --release -p armdyn --example reach [config/arms.toml] [ball radius m]`

use armdyn::{JointVector, load_arms};
use nalgebra::Vector3;
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let file = args.get(1).map_or("config/arms.toml", String::as_str);
    let ball_radius_m: f64 = args
        .get(2)
        .map_or(Ok(0.1058), |s| s.parse())
        .unwrap_or_else(|e| {
            eprintln!("ball radius: {e}");
            std::process::exit(2)
        });
    let arms = load_arms(Path::new(file)).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(2)
    });
    let arm = &arms.right;
    let lim = &arm.limits;
    // xorshift: a fixed set of starts, the same on every run.
    let mut s: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut uniform = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let starts: Vec<JointVector> = (0..200)
        .map(|_| {
            JointVector::from_fn(|i, _| {
                lim.lower_rad[i] + (lim.upper_rad[i] - lim.lower_rad[i]) * uniform()
            })
        })
        .collect();
    let reaches = |t: &Vector3<f64>| {
        starts
            .iter()
            .any(|q0| arm.inverse_kinematics_position(t, q0, 300).1 < 1e-4)
    };
    println!(
        "shoulders {:.3} m above the ball centre; lowest reachable handle above the floor (m), 1 cm steps",
        arms.shoulder_height_m()
    );
    print!("{:>22}", "hand ahead of shoulder");
    let ahead = [0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45];
    for x in ahead {
        print!("{x:>7.2}");
    }
    println!();
    for half_spacing in [0.19, 0.225, 0.26] {
        print!("{:>15} {half_spacing:.3}", "half spacing");
        for x in ahead {
            let mut lowest = None;
            let mut z = arms.shoulder_height_m();
            while z > 0.0 && reaches(&Vector3::new(x, -half_spacing, z)) {
                lowest = Some(z);
                z -= 0.01;
            }
            match lowest {
                Some(z) => print!("{:>7.2}", z + ball_radius_m),
                None => print!("{:>7}", "-"),
            }
        }
        println!();
    }
}
