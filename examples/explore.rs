use capsid::particles::*;
use capsid::pfc::*;
use capsid::scene::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let r: f64 = args[1].parse().unwrap();
    let tau: f64 = args[2].parse().unwrap();
    let scheme = if args[3] == "lin" { Scheme::Linearized } else { Scheme::Stabilized };
    let init = if args[4] == "rand" { Init::Random { amplitude: 0.1 } } else { Init::Icosahedral { frequency: args[4].parse().unwrap(), amplitude: 0.8, noise: 0.0 } };
    let h: f64 = args.get(5).map(|s| s.parse().unwrap()).unwrap_or(0.9);
    let scene = PfcScene { name: "x".into(), radius: Some(r), particles: None, h, epsilon: 0.4, rho_mean: -0.3, init, seed: 1, scheme, stabilization: 1.0, tau, t_max: 1e9, tolerance: 1e-7, check_interval: 10, defect_rule: DefectRule::Delaunay, threshold: 0.0, t_min: 0.0 };
    let t0 = std::time::Instant::now();
    let mut sim = Simulation::from_scene(&scene).unwrap();
    println!("nv {} setup {:?}", sim.mesh.n_vertices(), t0.elapsed());
    let m0 = sim.mass();
    let mut e_prev = sim.energy();
    let t1 = std::time::Instant::now();
    let mut nsteps = 0;
    let tmax: f64 = args.get(6).map(|s| s.parse().unwrap()).unwrap_or(2000.0);
    while sim.time < tmax {
        for _ in 0..10 { sim.step().unwrap(); nsteps += 1; }
        let e = sim.energy();
        let mx = sim.maxima(0.0);
        if nsteps % 10 == 0 { println!("t {:.1} E {:.6} dE/dt/E {:.2e} N {} mass drift {:.2e}", sim.time, e, (e - e_prev) / (10.0 * tau) / e.abs(), mx.len(), (sim.mass() - m0) / m0.abs()); }
        e_prev = e;
    }
    println!("per step {:?}", t1.elapsed() / nsteps);
    let mx = sim.maxima(0.0);
    let loc = locate(&sim.mesh, &sim.rho, &sim.laplace_rho(), &mx);
    let pts: Vec<[f64;3]> = loc.iter().map(|l| l.position).collect();
    match coordination_delaunay(&pts) { Ok(c) => { let mut h = std::collections::BTreeMap::new(); for x in c { *h.entry(x).or_insert(0) += 1; } println!("N {} coord {:?}", pts.len(), h) }, Err(e) => println!("err {e}") }
}
