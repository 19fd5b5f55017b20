//! One pipeline: `simulate` (in-process, on a paused clock) and `demo`
//! (loopback UDP, wall clock) fly the same daemon against the same
//! simulator, so they agree; and an in-process flight is a function of its
//! inputs.

use intentcas::encounter::Encounter;
use intentcas::sitl::flight::{self, Flight, FlightOptions, Transport};

fn paper_crossing() -> Encounter {
    let text = intentcas::scenarios::builtin("paper-crossing").expect("built-in");
    Encounter::from_toml_str(text, "paper-crossing").expect("valid")
}

fn summary(f: &Flight) -> String {
    format!(
        "min sep {:?} m at {:?} s, engagements {:?}, guided {:.1} s, completed {} at {:?}, steps {}, solves {}",
        f.sitl.min_separation_m,
        f.sitl.time_of_min_s,
        f.sitl
            .engagements
            .iter()
            .map(|e| (e.start_s, e.end_s))
            .collect::<Vec<_>>(),
        f.sitl.guided_s,
        f.sitl.mission_completed,
        f.sitl.time_to_complete_s,
        f.steps.len(),
        f.steps.iter().filter(|s| s.solve.is_some()).count(),
    )
}

#[test]
fn an_in_process_flight_is_the_same_every_time() {
    let started = std::time::Instant::now();
    let a = flight::fly_in_process(FlightOptions::new(paper_crossing())).expect("flies");
    eprintln!(
        "in-process: {} ({:.2} s wall)",
        summary(&a),
        started.elapsed().as_secs_f64()
    );
    let b = flight::fly_in_process(FlightOptions::new(paper_crossing())).expect("flies");
    assert!(
        a.sitl.daemon_seen && a.sitl.cas_ticks > 0,
        "{}",
        summary(&a)
    );
    assert_eq!(a.sitl.lockstep_misses, 0, "{}", summary(&a));
    assert!(
        !a.sitl.engagements.is_empty(),
        "the daemon never engaged: {}",
        summary(&a)
    );
    assert_eq!(a.sitl.trajectory.len(), b.sitl.trajectory.len());
    for (x, y) in a.sitl.trajectory.iter().zip(&b.sitl.trajectory) {
        assert_eq!((x.own, x.mode), (y.own, y.mode), "at {} s", x.t_s);
    }
    assert_eq!(a.sitl.engagements, b.sitl.engagements);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulate_and_demo_agree_on_paper_crossing() {
    let inproc = tokio::task::spawn_blocking(|| {
        flight::fly_in_process(FlightOptions::new(paper_crossing()))
    })
    .await
    .expect("task")
    .expect("flies");
    let mut options = FlightOptions::new(paper_crossing());
    options.transport = Transport::Loopback;
    options.sitl.speedup = Some(10.0);
    let udp = flight::fly(options, std::future::pending::<()>())
        .await
        .expect("flies");
    eprintln!("in-process: {}", summary(&inproc));
    eprintln!("loopback:   {}", summary(&udp));
    let (a, b) = (
        inproc.sitl.min_separation_m.expect("traffic"),
        udp.sitl.min_separation_m.expect("traffic"),
    );
    assert!(
        (a - b).abs() <= 0.5,
        "min separation {a} m in-process, {b} m on loopback"
    );
    assert_eq!(inproc.sitl.engagements.len(), udp.sitl.engagements.len());
    for (x, y) in inproc.sitl.engagements.iter().zip(&udp.sitl.engagements) {
        assert!(
            (x.start_s - y.start_s).abs() <= 1.0 && (x.end_s - y.end_s).abs() <= 1.0,
            "{x:?} vs {y:?}"
        );
    }
}
