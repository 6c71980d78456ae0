//! Benchmark: wall time per call of the arm model's hot-path functions and of the Eq. 4 law for
//! both arms (one controller tick), each beside a naive baseline computed in the same run:
//!
//! * FK + Jacobian vs the Jacobian by central differences of FK (14 FK calls),
//! * M by CRBA vs M by 7 RNEA calls (unit accelerations),
//! * inverse dynamics by RNEA vs M qdd + h (CRBA plus an RNEA bias pass),
//! * the Eq. 4 law (Cholesky solves, CRBA) vs the same law with explicit inverses of M and of
//!   J M^-1 J^T and M from RNEA columns; the two must give the same torques.
//!
//! It also counts heap allocations during the law's ticks (a counting global allocator): the hot
//! path must not allocate. The target is p99 <= 100 us per tick for both arms.
//!
//! `cargo run --release -p armdyn --example cost`

// Both arms by index: the models, laws and inputs are parallel arrays.
#![allow(clippy::needless_range_loop)]

use armdyn::{
    ArmModel, BaseMotion, DOF, ImpedanceInput, ImpedanceLaw, ImpedanceLawConfig, JointMatrix,
    JointVector, TaskJacobian, Wrench, load_arms,
};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Median and p99 of the per-call time (us) over `batches` batches of `per_batch` calls.
fn time_per_call(batches: usize, per_batch: usize, mut f: impl FnMut(usize)) -> (f64, f64) {
    let mut v: Vec<f64> = (0..batches)
        .map(|b| {
            let t0 = Instant::now();
            for i in 0..per_batch {
                f(b * per_batch + i);
            }
            t0.elapsed().as_secs_f64() * 1e6 / per_batch as f64
        })
        .collect();
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[(v.len() * 99) / 100])
}

fn jacobian_fd(arm: &ArmModel, q: &JointVector) -> TaskJacobian {
    let h = 1e-6;
    let mut j = TaskJacobian::zeros();
    for i in 0..DOF {
        let (mut qp, mut qm) = (*q, *q);
        qp[i] += h;
        qm[i] -= h;
        let (kp, km) = (arm.kinematics(&qp), arm.kinematics(&qm));
        let dp = (kp.tool_pos_m - km.tool_pos_m) / (2.0 * h);
        let d = kp.tool_rot * km.tool_rot.transpose();
        let s = (d - d.transpose()) * (0.5 / (2.0 * h));
        let dr = Vector3::new(s[(2, 1)], s[(0, 2)], s[(1, 0)]);
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&dp);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&dr);
    }
    j
}

fn mass_matrix_by_rnea(arm: &ArmModel, q: &JointVector) -> JointMatrix {
    let k = arm.kinematics(q);
    let mut m = JointMatrix::zeros();
    for i in 0..DOF {
        let mut e = JointVector::zeros();
        e[i] = 1.0;
        let col = arm
            .inverse_dynamics(
                &k,
                &JointVector::zeros(),
                &e,
                &BaseMotion::free(),
                &Wrench::ZERO,
            )
            .torque_nm;
        m.set_column(i, &col);
    }
    m
}

/// The Eq. 4 law written the naive way: explicit inverses, M from RNEA columns (no posture limits
/// zone or saturation active at the benchmark pose, so the torques must match the library's).
fn naive_law(
    arm: &ArmModel,
    cfg: &ImpedanceLawConfig,
    posture: &JointVector,
    inp: &ImpedanceInput,
) -> JointVector {
    let (q, qd) = (&inp.q_rad, &inp.qd_radps);
    let k = arm.kinematics(q);
    let j = k.tool_jacobian();
    let m = mass_matrix_by_rnea(arm, q);
    let minv = m.try_inverse().expect("M invertible");
    let mut a = j * minv * j.transpose();
    let reg = cfg.lambda_regularization * a.diagonal().max();
    for i in 0..6 {
        a[(i, i)] += reg;
    }
    let lambda = a.try_inverse().expect("Lambda");
    let lambda_v = a
        .fixed_view::<3, 3>(0, 0)
        .into_owned()
        .try_inverse()
        .expect("Lambda_v");
    let bias = arm.bias_torque(&k, qd, &inp.base) + arm.friction_torque(qd);
    let jbar_t = lambda * j * minv; // dynamically consistent inverse, transposed
    let xd = j * qd;
    let e = k.tool_pos_m - inp.target_pos_m;
    let ed = xd.fixed_rows::<3>(0) - inp.target_vel_mps;
    let sqrtm = |x: &Matrix3<f64>| {
        let s = SymmetricEigen::new(*x);
        s.eigenvectors
            * Matrix3::from_diagonal(&s.eigenvalues.map(f64::sqrt))
            * s.eigenvectors.transpose()
    };
    let kd = Matrix3::from_diagonal(&Vector3::from(cfg.stiffness_n_per_m));
    let sk = kd.map(f64::sqrt);
    let sl = sqrtm(&lambda_v);
    let sz = Matrix3::from_diagonal(&Vector3::from(cfg.damping_ratio).map(f64::sqrt));
    let d = sz * (sl * sk + sk * sl) * sz;
    let f_imp = -kd * e - d * ed;
    let w = xd.fixed_rows::<3>(3).into_owned();
    let mut acc = nalgebra::Vector6::zeros();
    acc.fixed_rows_mut::<3>(0).copy_from(&inp.target_acc_mps2);
    acc.fixed_rows_mut::<3>(3)
        .copy_from(&(-w * cfg.rotational_damping_per_s));
    let mut fimp6 = nalgebra::Vector6::zeros();
    fimp6.fixed_rows_mut::<3>(0).copy_from(&f_imp);
    let f = lambda * (acc - k.tool_jdot_qdot(qd)) + jbar_t * bias + fimp6;
    let (wp, zp) = (cfg.posture_frequency_radps, cfg.posture_damping_ratio);
    let tau0 = m * ((posture - q) * (wp * wp) - qd * (2.0 * zp * wp)) + bias;
    let nt = JointMatrix::identity() - j.transpose() * jbar_t;
    j.transpose() * f + nt * tau0
}

/// What the benchmarks run on: both arms, their laws at a hand-on-handle pose, and inputs that
/// vary from call to call (small joint motions about the pose).
struct Rig<'a> {
    models: [&'a ArmModel; 2],
    laws: Vec<ImpedanceLaw>,
    inputs: Vec<[ImpedanceInput; 2]>,
}

/// One benchmark: its name, this crate's function and the naive baseline, each called with the
/// call's index.
type Bench<'a> = (
    &'static str,
    Box<dyn FnMut(usize) + 'a>,
    Box<dyn FnMut(usize) + 'a>,
);

/// One row of the table: (name, ours (median, p99), baseline (median, p99)), us.
type Row<'a> = (&'a str, (f64, f64), (f64, f64));

/// The law's ticks timed one by one.
struct TickTimes {
    /// Per tick, both arms, sorted (us).
    sorted_us: Vec<f64>,
    /// Heap allocations during those ticks.
    allocs: usize,
}

impl TickTimes {
    fn quantile(&self, x: f64) -> f64 {
        self.sorted_us[((self.sorted_us.len() as f64 - 1.0) * x) as usize]
    }
}

fn main() {
    let arms = match load_arms(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/arms.toml"
    ))) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("cost: {e}");
            std::process::exit(1);
        }
    };
    let rig = Rig::at_handles([&arms.left, &arms.right]);
    rig.check_naive_law_agrees();
    let rows = rig.compare_with_baselines(1000, 20);
    let ticks = rig.time_law_ticks(100_000);
    print_report(&rows, &ticks, (1000, 20));
}

impl<'a> Rig<'a> {
    fn at_handles(models: [&'a ArmModel; 2]) -> Self {
        let targets = [
            Vector3::new(0.30, 0.25, 0.845),
            Vector3::new(0.30, -0.25, 0.845),
        ];
        let mut laws = Vec::new();
        let mut states = Vec::new();
        for (arm, target) in models.iter().zip(targets) {
            let (q, err) = arm.inverse_kinematics_position(&target, &arm.mid_range(), 200);
            if err > 1e-6 {
                eprintln!("cost: IK failed ({err} m)");
                std::process::exit(1);
            }
            let cfg = ImpedanceLawConfig {
                posture_rad: Some(q.into()),
                ..ImpedanceLawConfig::default()
            };
            laws.push(ImpedanceLaw::new((*arm).clone(), cfg).expect("law"));
            states.push((q, target));
        }
        let inputs = (0..256)
            .map(|i| {
                let s = (i as f64 * 0.37).sin();
                std::array::from_fn(|a| {
                    let (q, target) = states[a];
                    let mut inp = ImpedanceInput::hold(
                        q + JointVector::from_element(0.01 * s),
                        JointVector::from_element(0.2 * (i as f64 * 0.11).cos()),
                        target,
                        9.81,
                    );
                    inp.target_vel_mps = Vector3::new(0.05 * s, 0.0, 0.0);
                    inp
                })
            })
            .collect();
        Self {
            models,
            laws,
            inputs,
        }
    }

    fn input(&self, i: usize, a: usize) -> &ImpedanceInput {
        &self.inputs[i % self.inputs.len()][a]
    }

    /// The naive law must compute the same torques (exits if not).
    fn check_naive_law_agrees(&self) {
        let mut worst = 0.0f64;
        for inp in self.inputs.iter().take(32) {
            for a in 0..2 {
                let law = &self.laws[a];
                let o = law.torque(&inp[a]).expect("law");
                let naive = naive_law(self.models[a], law.config(), law.posture(), &inp[a]);
                if o.saturated.iter().any(|x| *x) || o.limit_active.iter().any(|x| *x) {
                    continue;
                }
                worst = worst.max((o.torque_nm - naive).amax());
            }
        }
        if worst > 1e-6 {
            eprintln!("cost: the naive law disagrees with the library by {worst:.3e} N m");
            std::process::exit(1);
        }
        println!("naive and library Eq. 4 torques agree to {worst:.1e} N m");
    }

    fn kinematics_bench(&self) -> Bench<'_> {
        (
            "FK + Jacobian",
            Box::new(|i| {
                for a in 0..2 {
                    black_box(
                        self.models[a]
                            .kinematics(&self.input(i, a).q_rad)
                            .tool_jacobian(),
                    );
                }
            }),
            Box::new(|i| {
                for a in 0..2 {
                    black_box(jacobian_fd(self.models[a], &self.input(i, a).q_rad));
                }
            }),
        )
    }

    fn mass_matrix_bench(&self) -> Bench<'_> {
        (
            "M(q) (incl. FK)",
            Box::new(|i| {
                for a in 0..2 {
                    let k = self.models[a].kinematics(&self.input(i, a).q_rad);
                    black_box(self.models[a].mass_matrix(&k));
                }
            }),
            Box::new(|i| {
                for a in 0..2 {
                    black_box(mass_matrix_by_rnea(self.models[a], &self.input(i, a).q_rad));
                }
            }),
        )
    }

    fn inverse_dynamics_bench(&self) -> Bench<'_> {
        let base = BaseMotion::upright(9.81);
        let qdd = JointVector::from_element(0.5);
        (
            "inverse dynamics (incl. FK)",
            Box::new(move |i| {
                for a in 0..2 {
                    let inp = self.input(i, a);
                    let k = self.models[a].kinematics(&inp.q_rad);
                    black_box(self.models[a].inverse_dynamics(
                        &k,
                        &inp.qd_radps,
                        &qdd,
                        &base,
                        &Wrench::ZERO,
                    ));
                }
            }),
            Box::new(move |i| {
                for a in 0..2 {
                    let inp = self.input(i, a);
                    let k = self.models[a].kinematics(&inp.q_rad);
                    let m = self.models[a].mass_matrix(&k);
                    black_box(m * qdd + self.models[a].bias_torque(&k, &inp.qd_radps, &base));
                }
            }),
        )
    }

    fn law_bench(&self) -> Bench<'_> {
        (
            "Eq. 4 law",
            Box::new(|i| {
                for a in 0..2 {
                    black_box(self.laws[a].torque(self.input(i, a)).expect("law"));
                }
            }),
            Box::new(|i| {
                for a in 0..2 {
                    let law = &self.laws[a];
                    black_box(naive_law(
                        self.models[a],
                        law.config(),
                        law.posture(),
                        self.input(i, a),
                    ));
                }
            }),
        )
    }

    /// Three rounds, ours and the baseline alternating; the best median of each is kept (the
    /// machine is shared: a round that was preempted only loses).
    fn compare_with_baselines(&self, batches: usize, per: usize) -> Vec<Row<'static>> {
        let mut benches = [
            self.kinematics_bench(),
            self.mass_matrix_bench(),
            self.inverse_dynamics_bench(),
            self.law_bench(),
        ];
        let mut rows: Vec<Row> = benches
            .iter()
            .map(|b| (b.0, (f64::INFINITY, 0.0), (f64::INFINITY, 0.0)))
            .collect();
        for _ in 0..3 {
            for (row, (_, ours, naive)) in rows.iter_mut().zip(benches.iter_mut()) {
                let o = time_per_call(batches, per, ours);
                let n = time_per_call(batches, per, naive);
                if o.0 < row.1.0 {
                    row.1 = o;
                }
                if n.0 < row.2.0 {
                    row.2 = n;
                }
            }
        }
        rows
    }

    /// The law: every tick timed on its own for the p99 (a tick is long enough to time), heap
    /// allocations counted after a warm-up.
    fn time_law_ticks(&self, ticks: usize) -> TickTimes {
        let both_arms = |i: usize| {
            for a in 0..2 {
                black_box(self.laws[a].torque(self.input(i, a)).expect("law"));
            }
        };
        for i in 0..1000 {
            both_arms(i);
        }
        let mut tick_us: Vec<f64> = Vec::with_capacity(ticks);
        let allocs_before = ALLOCS.load(Ordering::Relaxed);
        for i in 0..ticks {
            let t0 = Instant::now();
            both_arms(i);
            tick_us.push(t0.elapsed().as_secs_f64() * 1e6);
        }
        let allocs = ALLOCS.load(Ordering::Relaxed) - allocs_before;
        tick_us.sort_by(f64::total_cmp);
        TickTimes {
            sorted_us: tick_us,
            allocs,
        }
    }
}

fn print_report(rows: &[Row], ticks: &TickTimes, (batches, per): (usize, usize)) {
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "\nper call, both arms (us): median / p99 of {batches} batches of {per} calls, best of 3 rounds (load average {})",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "{:<30} {:>16} {:>16} {:>8}",
        "", "this crate", "naive baseline", "ratio"
    );
    for (name, (m, p99), (bm, bp99)) in rows {
        println!(
            "{name:<30} {m:>7.2} / {p99:>6.2} {bm:>7.2} / {bp99:>6.2} {:>8.2}",
            bm / m
        );
    }
    println!(
        "\nEq. 4 law, both arms, {} ticks timed one by one: median {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us (target p99 <= 100 us); {} heap allocations in those ticks",
        ticks.sorted_us.len(),
        ticks.quantile(0.5),
        ticks.quantile(0.99),
        ticks.quantile(0.999),
        ticks.quantile(1.0),
        ticks.allocs
    );
}
