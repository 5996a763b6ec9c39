//! scratch
#[cfg(test)]
mod tests {
    use crate::scene::PfcScene;
    use crate::stage1::{self, RunOptions};
    fn sc(h: f64, tau: f64, scheme: &str, tol: f64, ci: usize, tmax: f64) -> PfcScene {
        let mut v = serde_json::json!({"name":"x","particles":42,"h":h,
          "init":{"kind":"icosahedral","frequency":2},"tau":tau,"scheme":scheme,
          "tolerance":tol,"check_interval":ci,"t_max":tmax});
        if let Ok(r) = std::env::var("RADIUS") {
            v.as_object_mut().unwrap().remove("particles");
            v["radius"] = r.parse::<f64>().unwrap().into();
            v["init"] = serde_json::json!({"kind":"random","amplitude":0.1});
            v["seed"] = std::env::var("SEED")
                .unwrap_or("1".into())
                .parse::<u64>()
                .unwrap()
                .into();
        }
        if let Ok(s) = std::env::var("TMIN") { v["t_min"] = s.parse::<f64>().unwrap().into(); }
        if let Ok(s) = std::env::var("STAB") {
            v["stabilization"] = s.parse::<f64>().unwrap().into();
        }
        serde_json::from_value(v).unwrap()
    }
    #[test]
    #[ignore]
    fn explore() {
        let opts = RunOptions {
            progress: false,
            ..RunOptions::default()
        };
        let args: Vec<String> = std::env::var("EXP")
            .unwrap()
            .split(',')
            .map(|s| s.to_string())
            .collect();
        let s = sc(
            args[0].parse().unwrap(),
            args[1].parse().unwrap(),
            &args[2],
            args[3].parse().unwrap(),
            args[4].parse().unwrap(),
            args[5].parse().unwrap(),
        );
        let dir = std::path::PathBuf::from(format!("/tmp/explore/{}", args.join("_")));
        let t = std::time::Instant::now();
        match stage1::run(&s, &dir, &opts) {
            Ok(a) => println!("RES {:?} nv {} steps {} t {} wall {:.2} F {:.10} conv {} N {} ep {:?} eh {:?} gp {:?} gh {:?}", args, a.mesh.vertices, a.run.steps, a.run.simulated_time, a.run.wall_time_s, a.run.final_energy, a.run.converged, a.summary.n_particles, a.summary.pentamers.mean_energy_density, a.summary.hexamers.mean_energy_density, a.summary.pentamers.mean_g, a.summary.hexamers.mean_g),
            Err(e) => println!("RES {:?} ERR after {:.2}s: {e}", args, t.elapsed().as_secs_f64()),
        }
    }
}
