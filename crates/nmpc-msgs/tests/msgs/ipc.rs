//! Integration tests of the iceoryx2 helper layer. Every test uses its own `RunId::unique`
//! (hence its own iceoryx2 prefix), so tests run in parallel without seeing each other.

use std::io::{BufRead, BufReader};
use std::process::{Command as Proc, Stdio};
use std::time::Duration;

use nmpc_msgs::*;
use nmpc_rt::now_ns;

/// A fresh run plus a guard that removes its resources (incl. the persistent global_mgmt
/// segment) at the end of the test. Bind the guard first so it drops after the nodes.
fn run(tag: &str) -> (RunId, RemoveOnDrop) {
    let run = RunId::unique(tag).unwrap();
    (run.clone(), RemoveOnDrop::new(run))
}

fn measurement(k: u64) -> Measurement {
    Measurement {
        header: Header::new(k, k * 100_000),
        y: JointVec::from([0.1 * k as f64, -0.2]),
        applied_u: JointVec::from([1.0, 2.0]),
        applied_eta: JointVec::from([0.0, 0.5]),
        applied_seq: k.wrapping_sub(1),
        ..Measurement::default()
    }
}

#[test]
fn publish_then_receive_with_header_stamp() {
    let (run, _cleanup) = run("pubrecv");
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let sub =
        Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_loop()).unwrap();
    let publisher = Publisher::<Measurement>::create(&node, &topics).unwrap();
    assert_eq!(publisher.service(), format!("{run}/measurement"));

    let before = now_ns();
    let p = publisher.publish(&measurement(7)).unwrap();
    assert_eq!(p.delivered, 1);
    assert!(p.publish_time_ns >= before);

    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[sub.listener()]).unwrap();
    let got = waiter
        .recv_until(&sub, now_ns() + 100_000_000)
        .unwrap()
        .sample()
        .expect("sample");
    let mut expect = measurement(7);
    expect.header.publish_time_ns = p.publish_time_ns;
    assert_eq!(got, expect);
    assert_eq!(got.header.abi_version, ABI_VERSION);
    assert!(sub.try_recv().unwrap().is_none());
}

#[test]
fn second_publisher_is_refused() {
    let (run, _cleanup) = run("twopub");
    let node = create_node(&run, "a").unwrap();
    let other_node = create_node(&run, "b").unwrap();
    let topics = run.topics();
    let _first = Publisher::<Command>::create(&node, &topics).unwrap();
    for n in [&node, &other_node] {
        let err = Publisher::<Command>::create(n, &topics).unwrap_err();
        assert!(err.is_publisher_taken(), "unexpected error: {err}");
        assert!(
            err.to_string().contains("ExceedsMaxSupportedPublishers"),
            "{err}"
        );
    }
    // Dropping the first frees the slot.
    drop(_first);
    Publisher::<Command>::create(&other_node, &topics).unwrap();
}

#[test]
fn wait_is_bounded_by_an_absolute_deadline_with_us_precision() {
    let (run, _cleanup) = run("deadline");
    let node = create_node(&run, "t").unwrap();
    let sub = Subscriber::<Estimate>::create(&node, &run.topics(), SubscriberOptions::for_loop())
        .unwrap();
    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[sub.listener()]).unwrap();
    let mut overshoots = Vec::new();
    for i in 0..20u64 {
        let deadline = now_ns() + 200_000 + i * 13_000; // 200..450 us: far below 1 ms
        let r = waiter.recv_until(&sub, deadline).unwrap();
        let woke = now_ns();
        assert_eq!(r, Recv::DeadlineReached);
        assert!(woke >= deadline, "returned {} ns early", deadline - woke);
        overshoots.push(woke - deadline);
    }
    overshoots.sort_unstable();
    let median = overshoots[overshoots.len() / 2];
    eprintln!(
        "deadline overshoot: median {} us, worst {} us",
        median / 1000,
        overshoots.last().unwrap() / 1000
    );
    // iceoryx2's own timeouts are millisecond-granular; ours must not be (the median is
    // robust against the other tests loading the 2 CPUs in parallel).
    assert!(median < 500_000, "median overshoot {median} ns");
    // A deadline in the past returns at once.
    let t = now_ns();
    assert_eq!(
        waiter.recv_until(&sub, 1).unwrap(),
        Recv::<Estimate>::DeadlineReached
    );
    assert!(now_ns() - t < 5_000_000);
}

#[test]
fn cross_thread_wakeup_and_stale_sequence_discard() {
    let (run, _cleanup) = run("wake");
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let sub = Subscriber::<Command>::create(&node, &topics, SubscriberOptions::for_loop()).unwrap();
    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[sub.listener()]).unwrap();

    let topics2 = topics.clone();
    let run2 = run.clone();
    let handle = std::thread::spawn(move || {
        let node = create_node(&run2, "pub").unwrap();
        let p = Publisher::<Command>::create(&node, &topics2).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        // Two late answers to earlier ticks, then the wanted one.
        for k in [3u64, 4, 5] {
            let c = Command {
                header: Header::new(k, k * 100_000),
                u: JointVec::from([k as f64]),
                ..Command::default()
            };
            p.publish(&c).unwrap();
        }
        std::thread::sleep(Duration::from_millis(200));
    });
    let r = waiter
        .recv_seq_until(&sub, 5, now_ns() + 2_000_000_000)
        .unwrap();
    assert_eq!(r.discarded, 2);
    match r.outcome {
        Recv::Sample(c) => {
            assert_eq!(c.header.seq, 5);
            assert_eq!(c.u.as_slice(), &[5.0]);
            let latency = now_ns() - c.header.publish_time_ns;
            assert!(latency < 100_000_000, "latency {latency} ns");
        }
        other => panic!("unexpected {other:?}"),
    }
    handle.join().unwrap();
}

#[test]
fn dropped_publisher_is_reported() {
    let (run, _cleanup) = run("gone");
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let sub =
        Subscriber::<Truth>::create(&node, &topics, SubscriberOptions::for_monitor()).unwrap();
    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[sub.listener()]).unwrap();
    let p = Publisher::<Truth>::create(&node, &topics).unwrap();
    p.publish(&Truth::default()).unwrap();
    // The subscriber connects to the publisher inside receive(): it must have done so once
    // before the publisher goes, or it never sees that publisher's samples.
    let first = waiter.recv_until(&sub, now_ns() + 1_000_000_000).unwrap();
    assert!(matches!(first, Recv::Sample(_)), "{first:?}");
    let mut last = Truth::default();
    last.header.seq = 1;
    p.publish(&last).unwrap();
    drop(p);
    // The sample published just before the drop is still delivered, then the drop is
    // reported instead of a timeout.
    let second = waiter.recv_until(&sub, now_ns() + 1_000_000_000).unwrap();
    assert!(
        matches!(second, Recv::Sample(t) if t.header.seq == 1),
        "{second:?}"
    );
    let t = now_ns();
    assert_eq!(
        waiter.recv_until(&sub, now_ns() + 1_000_000_000).unwrap(),
        Recv::PublisherGone
    );
    assert!(now_ns() - t < 500_000_000);
}

#[test]
fn monitor_buffer_keeps_everything_and_publisher_never_blocks() {
    let (run, _cleanup) = run("deep");
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let monitor =
        Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_monitor())
            .unwrap();
    let lagging =
        Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_loop()).unwrap();
    let p = Publisher::<Measurement>::create(&node, &topics).unwrap();
    let n = 5_000u64; // 0.5 s of samples at 10 kHz, nobody reading
    let start = now_ns();
    for k in 0..n {
        p.publish(&measurement(k)).unwrap();
    }
    let elapsed = now_ns() - start;
    assert!(
        elapsed < 2_000_000_000,
        "publishing blocked: {elapsed} ns for {n} samples"
    );
    // The monitor lost nothing and sees them in order.
    let mut next = 0u64;
    let count = monitor
        .drain(|m| {
            assert_eq!(m.header.seq, next);
            next += 1;
        })
        .unwrap();
    assert_eq!(count as u64, n);
    // The loop subscriber's small buffer overflowed safely: it holds the newest LOOP_BUFFER.
    let (latest, skipped) = lagging.try_recv_latest().unwrap().unwrap();
    assert_eq!(latest.header.seq, n - 1);
    assert_eq!(skipped, LOOP_BUFFER - 1);
}

#[test]
fn waiter_on_several_listeners() {
    let (run, _cleanup) = run("multi");
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let s1 = Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_monitor())
        .unwrap();
    let s2 =
        Subscriber::<Command>::create(&node, &topics, SubscriberOptions::for_monitor()).unwrap();
    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[s1.listener(), s2.listener()]).unwrap();
    let p2 = Publisher::<Command>::create(&node, &topics).unwrap();
    p2.publish(&Command::default()).unwrap();
    assert_eq!(
        waiter.wait_until(now_ns() + 1_000_000_000).unwrap(),
        WaitEvent::Notified
    );
    assert!(s1.try_recv().unwrap().is_none());
    assert!(s2.try_recv().unwrap().is_some());
    // Drained: the next wait times out.
    assert_eq!(
        waiter.wait_until(now_ns() + 2_000_000).unwrap(),
        WaitEvent::DeadlineReached
    );
}

#[test]
fn control_history_reaches_late_subscribers() {
    let (run, _cleanup) = run("ctl");
    let node = create_node(&run, "launcher").unwrap();
    let topics = run.topics();
    let p = Publisher::<Control>::create(&node, &topics).unwrap();
    let start = Control::start(0, TimingMode::Lockstep, now_ns(), 100_000, 10);
    p.publish(&start).unwrap();
    let late =
        Subscriber::<Control>::create(&node, &topics, SubscriberOptions::for_control()).unwrap();
    // History is delivered on the publisher's next update; a notify-free poll loop is enough.
    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[late.listener()]).unwrap();
    p.publish(&Control::stop(1, ControlCommand::Stop)).unwrap();
    let first = waiter
        .recv_until(&late, now_ns() + 1_000_000_000)
        .unwrap()
        .sample()
        .unwrap();
    assert_eq!(first.command(), Ok(ControlCommand::Start));
    assert_eq!(first.mode(), Ok(TimingMode::Lockstep));
    let second = late.try_recv().unwrap().unwrap();
    assert_eq!(second.command(), Ok(ControlCommand::Stop));
}

#[test]
fn clean_shutdown_leaves_no_files() {
    let (run, _cleanup) = run("clean");
    {
        let node = create_node(&run, "t").unwrap();
        let topics = run.topics();
        let _p = Publisher::<Truth>::create(&node, &topics).unwrap();
        let _s =
            Subscriber::<Truth>::create(&node, &topics, SubscriberOptions::for_monitor()).unwrap();
        let files = run_files(&run).unwrap();
        assert!(
            files.iter().any(|f| f.starts_with(SHM_DIR)),
            "no shm files while running: {files:?}"
        );
        assert_eq!(list_nodes(&run).unwrap().len(), 1);
    }
    // iceoryx2 removes its services, ports and node files itself, but keeps the persistent
    // per-prefix "global_mgmt" segment (node counter) in /dev/shm.
    let left = run_files(&run).unwrap();
    assert!(
        left.iter()
            .all(|f| f.to_string_lossy().ends_with(".global_mgmt")),
        "{left:?}"
    );
    assert!(list_nodes(&run).unwrap().is_empty());
    let removal = remove_run_resources(&run).unwrap();
    assert_eq!(removal.removed, left);
    assert_eq!(run_files(&run).unwrap(), Vec::<std::path::PathBuf>::new());
}

/// Child side of `killed_process_is_cleaned_up`: only does something when spawned by it.
#[test]
#[ignore = "helper process for killed_process_is_cleaned_up"]
fn helper_child_process() {
    let Ok(id) = std::env::var("NMPC_MSGS_CHILD_RUN") else {
        return;
    };
    let run = RunId::new(&id).unwrap();
    let node = create_node(&run, "victim").unwrap();
    let topics = run.topics();
    let _p = Publisher::<Measurement>::create(&node, &topics).unwrap();
    let _s = Subscriber::<Command>::create(&node, &topics, SubscriberOptions::for_loop()).unwrap();
    println!("READY");
    std::thread::sleep(Duration::from_secs(60));
}

#[test]
fn killed_process_is_cleaned_up() {
    let (run, _cleanup) = run("kill");
    let shm_before: Vec<_> = run_files(&run).unwrap();
    assert!(shm_before.is_empty());

    let mut child = Proc::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "ipc::helper_child_process",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env("NMPC_MSGS_CHILD_RUN", run.as_str())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    assert!(lines.any(|l| l.map(|l| l.contains("READY")).unwrap_or(false)));

    // A live node refuses removal.
    let nodes = list_nodes(&run).unwrap();
    assert_eq!(nodes.len(), 1);
    assert_eq!(nodes[0].liveness, NodeLiveness::Alive);
    assert_eq!(nodes[0].name.as_deref(), Some("victim"));
    assert_eq!(nodes[0].pid, Some(child.id() as i32));
    assert!(matches!(
        remove_run_resources(&run),
        Err(IpcError::RunStillAlive { alive: 1, .. })
    ));

    child.kill().unwrap(); // SIGKILL: no cleanup in the child
    child.wait().unwrap();
    let leftovers = run_files(&run).unwrap();
    assert!(!leftovers.is_empty(), "the killed child left nothing?");
    let nodes = list_nodes(&run).unwrap();
    assert_eq!(nodes.len(), 1);
    assert_eq!(nodes[0].liveness, NodeLiveness::Dead);

    // While dead, the command topic's publisher slot is still free (the dead node held only
    // a subscriber there) and a new process can take over the measurement topic after cleanup.
    let report = cleanup_dead_nodes(&run).unwrap();
    assert_eq!(report.cleaned.len(), 1, "{report:?}");
    assert!(report.failed.is_empty());
    assert!(list_nodes(&run).unwrap().is_empty());
    {
        let node = create_node(&run, "successor").unwrap();
        Publisher::<Measurement>::create(&node, &run.topics()).unwrap();
    }

    let removal = remove_run_resources(&run).unwrap();
    let after = run_files(&run).unwrap();
    eprintln!(
        "leftovers after kill: {leftovers:#?}\nremoved by sweep: {:?}, after: {after:?}",
        removal.removed
    );
    assert!(after.is_empty(), "{after:?}");
}

#[test]
fn shared_memory_footprint_is_bounded() {
    let (run, _cleanup) = run("footprint");
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let _m = Publisher::<Measurement>::create(&node, &topics).unwrap();
    let _e = Publisher::<Estimate>::create(&node, &topics).unwrap();
    let _c = Publisher::<Command>::create(&node, &topics).unwrap();
    let _t = Publisher::<Truth>::create(&node, &topics).unwrap();
    let _k = Publisher::<Control>::create(&node, &topics).unwrap();
    let mut total = 0u64;
    for f in run_files(&run).unwrap() {
        let len = std::fs::metadata(&f).map(|m| m.len()).unwrap_or(0);
        if f.to_string_lossy().ends_with(".data") {
            eprintln!("data segment {:>10} bytes", len);
        }
        total += len;
    }
    eprintln!("total run files: {:.1} MB", total as f64 / 1e6);
    // Five publishers with MONITOR_BUFFER-deep subscriber queues: keep it well below RAM.
    assert!(total < 200_000_000, "{total} bytes");
}

#[test]
fn port_counts_follow_ports_and_watchers_own_none() {
    let (run, _cleanup) = run("counts");
    let node = create_node(&run, "plant").unwrap();
    let peer = create_node(&run, "peer").unwrap();
    let topics = run.topics();
    let watch = TopicWatch::<Estimate>::open(&node, &topics).unwrap();
    assert_eq!(watch.service(), format!("{run}/estimate"));
    assert_eq!(watch.counts(), PortCounts::default());
    assert!(!watch.counts().satisfies(1, 0));

    let p = Publisher::<Estimate>::create(&peer, &topics).unwrap();
    assert_eq!((p.subscriber_count(), p.listener_count()), (0, 0));
    assert!(watch.counts().satisfies(1, 0));
    let s1 = Subscriber::<Estimate>::create(&peer, &topics, SubscriberOptions::for_loop()).unwrap();
    let s2 =
        Subscriber::<Estimate>::create(&node, &topics, SubscriberOptions::for_monitor()).unwrap();
    let expect = PortCounts {
        publishers: 1,
        subscribers: 2,
        notifiers: 1,
        listeners: 2,
    };
    for counts in [watch.counts(), p.counts(), s1.counts(), s2.counts()] {
        assert_eq!(counts, expect);
    }
    assert_eq!((p.subscriber_count(), p.listener_count()), (2, 2));
    assert_eq!((s1.publisher_count(), s1.notifier_count()), (1, 1));
    assert!(expect.satisfies(1, 2) && expect.satisfies(1, 1));
    assert!(!expect.satisfies(1, 3) && !expect.satisfies(0, 2));
    assert_eq!(
        expect.to_string(),
        "1 publisher(s) / 1 notifier(s), 2 subscriber(s) / 2 listener(s)"
    );

    drop(s1);
    assert_eq!(p.subscriber_count(), 1);
    assert_eq!(p.listener_count(), 1);
    drop(p);
    assert_eq!(s2.publisher_count(), 0);
    assert_eq!(watch.counts().subscribers, 1);
}

/// A subscriber that never called `receive()` still gets every sample published after it was
/// counted: the publisher connects in `send()`. This is what lets the plant start right after
/// the expected counts are reached without losing tick 0.
#[test]
fn samples_published_as_soon_as_counted_are_not_lost() {
    let (run, _cleanup) = run("first");
    let topics = run.topics();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
    let (run2, topics2) = (run.clone(), topics.clone());
    let consumer = std::thread::spawn(move || {
        let node = create_node(&run2, "consumer").unwrap();
        let sub = Subscriber::<Measurement>::create(&node, &topics2, SubscriberOptions::for_loop())
            .unwrap();
        let ctx = WaitCtx::new().unwrap();
        let waiter = ctx.waiter(&[sub.listener()]).unwrap();
        // No publisher yet: connecting is a no-op that must not fail.
        sub.connect().unwrap();
        ready_tx.send(()).unwrap();
        go_rx.recv().unwrap();
        // Nothing received before the publisher started: the very first receive gets tick 0.
        let mut seen = Vec::new();
        for k in 0..3u64 {
            match waiter.recv_until(&sub, now_ns() + 1_000_000_000).unwrap() {
                Recv::Sample(m) => seen.push(m.header.seq),
                other => panic!("tick {k}: {other:?}"),
            }
        }
        seen
    });
    ready_rx.recv().unwrap();
    let node = create_node(&run, "producer").unwrap();
    let p = Publisher::<Measurement>::create(&node, &topics).unwrap();
    assert!(p.counts().satisfies(1, 1));
    // Connecting ahead of the first publish changes nothing but when the cost is paid.
    p.connect().unwrap();
    for k in 0..3 {
        assert_eq!(p.publish(&measurement(k)).unwrap().delivered, 1);
    }
    go_tx.send(()).unwrap();
    assert_eq!(consumer.join().unwrap(), vec![0, 1, 2]);
}
