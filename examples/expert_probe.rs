use kubm::sim::rng::Rng;
use kubm::sim::tasks::*;
use kubm::sim::world::*;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = TaskKind::from_name(&args[1]).unwrap();
    let n: u64 = args[2].parse().unwrap();
    let verbose = args.len() > 3;
    let mut ok = 0;
    let t0 = std::time::Instant::now();
    for seed in 0..n {
        let mut rng = Rng::derive(0, seed);
        let inst = TaskInstance::sample(task, &mut rng);
        let mut w = World::new(inst.shape, inst.object, &HOME);
        let mut ex = Expert::new(task);
        let mut count = 0;
        for t in 0..100 {
            let a = ex.act(&w, inst.goal.as_deref());
            w.set_targets(&a);
            w.step();
            if success_now(task, &w, inst.goal.as_deref()) {
                count += 1;
            }
            if verbose && t % 5 == 0 {
                let p = w.object_pose();
                let q = w.q();
                println!("t{t} obj ({:.3},{:.3},{:.2}) q [{:.3},{:.3},{:.2}] a [{:.3},{:.3},{:.2}] f {:.2} {:.2} {:.2} door {:.2}", p.x_m, p.y_m, p.theta_rad, q[0], q[1], q[2], a[0], a[1], a[2], q[3], q[4], q[5], door_angle(&w));
            }
        }
        let p = w.object_pose();
        let s = count >= SUCCESS_STEPS;
        if s { ok += 1 }
        if !s || verbose {
            println!("seed {seed}: success {s} count {count} obj ({:.3},{:.3},{:.2}) goal {:?} door {:.2}", p.x_m, p.y_m, p.theta_rad, inst.goal, door_angle(&w));
        }
    }
    println!("{}: {ok}/{n} in {:?}", task.name(), t0.elapsed());
}
