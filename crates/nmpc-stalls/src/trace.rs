//! The kernel's trace events of the loop's CPUs, as tracefs prints them in its text `trace`
//! file (one line per event), and the per-CPU trace they make.
//!
//! A line is `TASK-PID [CPU] FLAGS SECONDS.MICROS: EVENT: FIELDS`, e.g.
//!
//! ```text
//!  kworker/1:1H-95  [001] d..2.  1170.062751: sched_switch: prev_comm=kworker/1:1H prev_pid=95 prev_prio=100 prev_state=I ==> next_comm=plant-proc next_pid=1234 next_prio=19
//! ```
//!
//! A task's name can hold spaces (`lto cgu.11`), so fields are cut at the next key, not at
//! spaces. Task names are interned ([`Names`]): a 20 s trace has millions of events and a few
//! dozen names.

use std::collections::HashMap;

/// An interned task, interrupt or softirq name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NameId(pub u32);

/// The names of a trace, each stored once.
#[derive(Debug, Clone, Default)]
pub struct Names {
    ids: HashMap<String, NameId>,
    names: Vec<String>,
}

impl Names {
    /// The id of `name`, interning it on first sight.
    pub fn id(&mut self, name: &str) -> NameId {
        if let Some(&id) = self.ids.get(name) {
            return id;
        }
        let id = NameId(self.names.len() as u32);
        self.names.push(name.to_string());
        self.ids.insert(name.to_string(), id);
        id
    }

    /// The id of `name`, if it was seen.
    pub fn lookup(&self, name: &str) -> Option<NameId> {
        self.ids.get(name).copied()
    }

    /// The name of `id`.
    pub fn name(&self, id: NameId) -> &str {
        &self.names[id.0 as usize]
    }
}

/// A task: its name (`comm`) and its thread id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Task {
    /// Its `comm` (at most 15 bytes in the kernel).
    pub name: NameId,
    /// Its thread id (0: the idle task).
    pub pid: u32,
}

/// What an event says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `sched_switch`: `next` runs from now on.
    Switch {
        /// The task switched to.
        next: Task,
    },
    /// `sched_wakeup` (or `sched_waking`, `sched_wakeup_new`): nothing changes on this CPU.
    Wakeup,
    /// `irq_handler_entry`: a device interrupt's handler starts.
    IrqEntry {
        /// Its handler's name (`virtio1-req.0`).
        name: NameId,
    },
    /// `irq_handler_exit`.
    IrqExit,
    /// `softirq_entry`.
    SoftirqEntry {
        /// Its action (`TIMER`, `BLOCK`, `RCU`, ...).
        name: NameId,
    },
    /// `softirq_exit`.
    SoftirqExit,
    /// An x86 vector's `..._entry` (`local_timer_entry`, `reschedule_entry`, ...).
    VectorEntry {
        /// The vector's name (`local_timer`).
        name: NameId,
    },
    /// The vector's `..._exit`.
    VectorExit,
    /// Any other event: it only shows that the CPU was there.
    Other,
}

/// One trace event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Event {
    /// When, ns of the trace's clock (`mono`: CLOCK_MONOTONIC).
    pub ts_ns: u64,
    /// The CPU it happened on.
    pub cpu: u32,
    /// The task that was running (the line's `TASK-PID`; `None` when tracefs did not know
    /// its name: `<...>`).
    pub task: Option<Task>,
    /// What it says.
    pub kind: Kind,
}

/// One line of the text trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Line {
    /// An event.
    Event(Event),
    /// `CPU:N [LOST M EVENTS]`: the ring lost events of CPU `cpu` here.
    Lost {
        /// The CPU.
        cpu: u32,
        /// How many.
        count: u64,
    },
    /// A comment or an empty line.
    Nothing,
}

/// A line that is not a trace event.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("not a trace event line ({why}): {line:?}")]
pub struct ParseError {
    /// What was wrong.
    pub why: &'static str,
    /// The line (its first 200 bytes).
    pub line: String,
}

fn bad(why: &'static str, line: &str) -> ParseError {
    let mut end = line.len().min(200);
    while !line.is_char_boundary(end) {
        end -= 1;
    }
    ParseError {
        why,
        line: line[..end].to_string(),
    }
}

/// Parses one line of tracefs' text `trace`.
pub fn parse_line(line: &str, names: &mut Names) -> Result<Line, ParseError> {
    let t = line.trim();
    if t.is_empty() || t.starts_with('#') {
        return Ok(Line::Nothing);
    }
    if let Some(rest) = t.strip_prefix("CPU:") {
        return parse_lost(rest).ok_or_else(|| bad("a CPU line that is not a lost count", line));
    }
    let (open, close) = cpu_bracket(line).ok_or_else(|| bad("no [CPU] field", line))?;
    let cpu: u32 = line[open + 1..close]
        .parse()
        .map_err(|_| bad("the CPU is not a number", line))?;
    let task = parse_task(line[..open].trim(), names);
    let mut rest = line[close + 1..].trim_start();
    // The flags column (`d..2.`) is there unless the `irq-info` option is off.
    let mut ts = None;
    for _ in 0..2 {
        let (tok, after) = rest
            .split_once(' ')
            .ok_or_else(|| bad("no time stamp", line))?;
        rest = after.trim_start();
        if let Some(num) = tok.strip_suffix(':') {
            ts = Some(parse_seconds(num).ok_or_else(|| bad("a bad time stamp", line))?);
            break;
        }
    }
    let ts_ns = ts.ok_or_else(|| bad("no time stamp", line))?;
    let (event, fields) = match rest.split_once(": ") {
        Some((e, f)) => (e, f),
        None => (rest.trim_end_matches(':'), ""),
    };
    let kind = parse_kind(event, fields, names).ok_or_else(|| bad("bad fields", line))?;
    Ok(Line::Event(Event {
        ts_ns,
        cpu,
        task,
        kind,
    }))
}

fn parse_lost(rest: &str) -> Option<Line> {
    let (cpu, rest) = rest.split_once(' ')?;
    let count = rest.trim().strip_prefix("[LOST ")?.split(' ').next()?;
    Some(Line::Lost {
        cpu: cpu.parse().ok()?,
        count: count.parse().ok()?,
    })
}

/// The byte offsets of the first ` [digits]` of the line.
fn cpu_bracket(line: &str) -> Option<(usize, usize)> {
    let b = line.as_bytes();
    let mut i = 0;
    while let Some(off) = line[i..].find(" [") {
        let open = i + off + 1;
        let digits = b[open + 1..]
            .iter()
            .take_while(|c| c.is_ascii_digit())
            .count();
        let close = open + 1 + digits;
        if digits > 0 && b.get(close) == Some(&b']') {
            return Some((open, close));
        }
        i = open;
    }
    None
}

/// `comm-pid`; `None` for `<...>` (a name tracefs had not saved).
fn parse_task(field: &str, names: &mut Names) -> Option<Task> {
    let (comm, pid) = field.rsplit_once('-')?;
    if comm == "<...>" {
        return None;
    }
    let pid = pid.parse().ok()?;
    let comm = if comm == "<idle>" { "swapper" } else { comm };
    Some(Task {
        name: names.id(comm),
        pid,
    })
}

/// `1170.062751` (any number of fraction digits up to 9) as ns.
fn parse_seconds(s: &str) -> Option<u64> {
    let (int, frac) = s.split_once('.').unwrap_or((s, ""));
    if frac.len() > 9 || !frac.bytes().all(|c| c.is_ascii_digit()) {
        return None;
    }
    let secs: u64 = int.parse().ok()?;
    let mut ns: u64 = if frac.is_empty() {
        0
    } else {
        frac.parse().ok()?
    };
    for _ in frac.len()..9 {
        ns *= 10;
    }
    secs.checked_mul(1_000_000_000)?.checked_add(ns)
}

/// The text between `key` and the next `until` (or the end).
fn field<'a>(fields: &'a str, key: &str, until: Option<&str>) -> Option<&'a str> {
    let start = fields.find(key)? + key.len();
    let rest = &fields[start..];
    Some(match until {
        Some(u) => &rest[..rest.find(u)?],
        None => rest.split(' ').next().unwrap_or(rest),
    })
}

fn parse_kind(event: &str, fields: &str, names: &mut Names) -> Option<Kind> {
    Some(match event {
        "sched_switch" => {
            let comm = field(fields, "==> next_comm=", Some(" next_pid="))?;
            let pid = field(fields, " next_pid=", None)?.parse().ok()?;
            Kind::Switch {
                next: Task {
                    name: names.id(comm),
                    pid,
                },
            }
        }
        "sched_wakeup" | "sched_waking" | "sched_wakeup_new" => Kind::Wakeup,
        "irq_handler_entry" => Kind::IrqEntry {
            // The name runs to the end of the line.
            name: names.id(fields.split_once("name=")?.1.trim_end()),
        },
        "irq_handler_exit" => Kind::IrqExit,
        "softirq_entry" => {
            let action = field(fields, "[action=", Some("]"))?;
            Kind::SoftirqEntry {
                name: names.id(action),
            }
        }
        "softirq_exit" => Kind::SoftirqExit,
        e => match (e.strip_suffix("_entry"), e.strip_suffix("_exit")) {
            (Some(v), _) => Kind::VectorEntry { name: names.id(v) },
            (_, Some(_)) => Kind::VectorExit,
            _ => Kind::Other,
        },
    })
}

/// The events of one CPU and the span the trace covers on it.
#[derive(Debug, Clone, Default)]
pub struct CpuTrace {
    /// The CPU.
    pub cpu: u32,
    /// The trace covers `[from_ns, to_ns]` on it: from the start of tracing (or its first
    /// event, when the ring overwrote older ones) to the end of tracing.
    pub from_ns: u64,
    /// See `from_ns`.
    pub to_ns: u64,
    /// Its events in time order.
    pub events: Vec<Event>,
    /// The ring lost events (`[LOST n EVENTS]`) after the CPU's event of each of these
    /// times (`from_ns` when before its first).
    pub lost_after_ns: Vec<u64>,
}

/// A trace of the loop's CPUs.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// Every name seen.
    pub names: Names,
    /// One per traced CPU, by CPU number.
    pub cpus: Vec<CpuTrace>,
}

impl Trace {
    /// An empty trace of `cpus`, each covering `[from_ns, to_ns]` until told otherwise.
    pub fn new(cpus: &[u32], from_ns: u64, to_ns: u64) -> Self {
        Self {
            names: Names::default(),
            cpus: cpus
                .iter()
                .map(|&cpu| CpuTrace {
                    cpu,
                    from_ns,
                    to_ns,
                    ..CpuTrace::default()
                })
                .collect(),
        }
    }

    fn cpu_mut(&mut self, cpu: u32) -> Option<&mut CpuTrace> {
        self.cpus.iter_mut().find(|c| c.cpu == cpu)
    }

    /// Adds a parsed line (events of a CPU not traced are ignored); returns whether it was
    /// an event kept.
    pub fn push(&mut self, line: Line) -> bool {
        match line {
            Line::Event(e) => match self.cpu_mut(e.cpu) {
                Some(c) => {
                    c.events.push(e);
                    true
                }
                None => false,
            },
            Line::Lost { cpu, .. } => {
                if let Some(c) = self.cpu_mut(cpu) {
                    let at = c.events.last().map_or(c.from_ns, |e| e.ts_ns);
                    c.lost_after_ns.push(at);
                }
                false
            }
            Line::Nothing => false,
        }
    }

    /// Puts each CPU's events in time order (tracefs merges the CPUs' rings by time; this
    /// makes sure) and, for a CPU whose ring overwrote its oldest events, starts its
    /// coverage at its first event.
    pub fn finish(&mut self, overwritten: &[u32]) {
        for c in &mut self.cpus {
            if !c.events.windows(2).all(|w| w[0].ts_ns <= w[1].ts_ns) {
                c.events.sort_by_key(|e| e.ts_ns);
            }
            if overwritten.contains(&c.cpu) {
                if let Some(first) = c.events.first() {
                    c.from_ns = c.from_ns.max(first.ts_ns);
                }
            }
        }
    }

    /// Events of every CPU.
    pub fn events(&self) -> usize {
        self.cpus.iter().map(|c| c.events.len()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(line: &str, names: &mut Names) -> Event {
        match parse_line(line, names).unwrap() {
            Line::Event(e) => e,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_switch_names_the_next_task_even_with_spaces_in_names() {
        let mut n = Names::default();
        let e = event("      lto cgu.11-20899   [001] d..2.  1170.068116: sched_switch: prev_comm=lto cgu.11 prev_pid=20899 prev_prio=130 prev_state=R ==> next_comm=kworker/1:2 next_pid=19120 next_prio=120", &mut n);
        assert_eq!(e.cpu, 1);
        assert_eq!(e.ts_ns, 1_170_068_116_000);
        let t = e.task.unwrap();
        assert_eq!((n.name(t.name), t.pid), ("lto cgu.11", 20899));
        let Kind::Switch { next } = e.kind else {
            panic!("{e:?}")
        };
        assert_eq!((n.name(next.name), next.pid), ("kworker/1:2", 19120));
    }

    #[test]
    fn interrupts_softirqs_and_vectors_are_named() {
        let mut n = Names::default();
        let e = event(
            "<idle>-0 [001] d.h1. 10.000001: irq_handler_entry: irq=24 name=virtio1-req.0",
            &mut n,
        );
        assert!(matches!(e.kind, Kind::IrqEntry { name } if n.name(name) == "virtio1-req.0"));
        assert_eq!(n.name(e.task.unwrap().name), "swapper");
        let e = event(
            "x-1 [000] ..s1. 10.5: softirq_entry: vec=4 [action=BLOCK]",
            &mut n,
        );
        assert_eq!((e.cpu, e.ts_ns), (0, 10_500_000_000));
        assert!(matches!(e.kind, Kind::SoftirqEntry { name } if n.name(name) == "BLOCK"));
        let e = event(
            "x-1 [000] d.h.. 11.000002: local_timer_entry: vector=236",
            &mut n,
        );
        assert!(matches!(e.kind, Kind::VectorEntry { name } if n.name(name) == "local_timer"));
        let e = event(
            "<...>-7 [000] d.h.. 11.000003: local_timer_exit: vector=236",
            &mut n,
        );
        assert_eq!((e.task, e.kind), (None, Kind::VectorExit));
        let e = event(
            "x-1 [000] d.h.. 11.000004: sched_wakeup: comm=a pid=3 prio=120 target_cpu=000",
            &mut n,
        );
        assert_eq!(e.kind, Kind::Wakeup);
    }

    #[test]
    fn comments_lost_events_and_garbage_are_told_apart() {
        let mut n = Names::default();
        assert_eq!(parse_line("# tracer: nop", &mut n).unwrap(), Line::Nothing);
        assert_eq!(
            parse_line("CPU:1 [LOST 1234 EVENTS]", &mut n).unwrap(),
            Line::Lost {
                cpu: 1,
                count: 1234
            }
        );
        let err = parse_line("hello world", &mut n).unwrap_err();
        assert_eq!(err.why, "no [CPU] field");
        let err = parse_line("a-1 [001] d..2. x.y: sched_switch: ", &mut n).unwrap_err();
        assert_eq!(err.why, "a bad time stamp");
    }

    #[test]
    fn a_trace_keeps_its_cpus_and_marks_losses() {
        let mut n = Names::default();
        let mut t = Trace::new(&[1], 5, 50_000_000_000);
        for l in [
            "a-1 [001] d..2. 10.000002: sched_wakeup: comm=a pid=3 prio=120 target_cpu=001",
            "a-1 [000] d..2. 10.000001: sched_wakeup: comm=a pid=3 prio=120 target_cpu=001",
            "CPU:1 [LOST 3 EVENTS]",
            "a-1 [001] d..2. 10.000001: sched_wakeup: comm=a pid=3 prio=120 target_cpu=001",
        ] {
            let line = parse_line(l, &mut n).unwrap();
            t.push(line);
        }
        t.names = n;
        assert_eq!(t.cpus[0].lost_after_ns, vec![10_000_002_000]);
        t.finish(&[1]);
        assert_eq!(t.events(), 2);
        assert_eq!(t.cpus[0].events[0].ts_ns, 10_000_001_000);
        assert_eq!(t.cpus[0].from_ns, 10_000_001_000);
    }
}
