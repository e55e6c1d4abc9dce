//! The Meta-World tasks and their language instructions (one sentence each;
//! the language input of the video and action models).

/// (task, instruction) for the 50 Meta-World v3 tasks.
pub const TASKS: &[(&str, &str)] = &[
    ("assembly-v3", "pick up the nut and place it onto the peg"),
    ("basketball-v3", "dunk the basketball into the basket"),
    ("bin-picking-v3", "grasp the puck from one bin and place it into the other bin"),
    ("box-close-v3", "grasp the cover and close the box with it"),
    ("button-press-topdown-v3", "press the button from the top"),
    ("button-press-topdown-wall-v3", "bypass the wall and press the button from the top"),
    ("button-press-v3", "press the button"),
    ("button-press-wall-v3", "bypass the wall and press the button"),
    ("coffee-button-v3", "push the button on the coffee machine"),
    ("coffee-pull-v3", "pull the mug from the coffee machine"),
    ("coffee-push-v3", "push the mug under the coffee machine"),
    ("dial-turn-v3", "rotate the dial 180 degrees"),
    ("disassemble-v3", "pick the nut out of the peg"),
    ("door-close-v3", "close the door with a revolving joint"),
    ("door-lock-v3", "lock the door by rotating the lock clockwise"),
    ("door-open-v3", "open the door with a revolving joint"),
    ("door-unlock-v3", "unlock the door by rotating the lock counter-clockwise"),
    ("hand-insert-v3", "insert the gripper into the hole"),
    ("drawer-close-v3", "push and close the drawer"),
    ("drawer-open-v3", "open the drawer"),
    ("faucet-open-v3", "rotate the faucet counter-clockwise"),
    ("faucet-close-v3", "rotate the faucet clockwise"),
    ("hammer-v3", "hammer the screw on the wall"),
    ("handle-press-side-v3", "press the handle down sideways"),
    ("handle-press-v3", "press the handle down"),
    ("handle-pull-side-v3", "pull the handle up sideways"),
    ("handle-pull-v3", "pull the handle up"),
    ("lever-pull-v3", "pull the lever down 90 degrees"),
    ("pick-place-wall-v3", "pick the puck, bypass the wall and place the puck at the goal"),
    ("pick-out-of-hole-v3", "pick up the puck from the hole"),
    ("pick-place-v3", "pick and place the puck at the goal"),
    ("plate-slide-v3", "slide the plate into the cabinet"),
    ("plate-slide-side-v3", "slide the plate into the cabinet sideways"),
    ("plate-slide-back-v3", "get the plate from the cabinet"),
    ("plate-slide-back-side-v3", "get the plate from the cabinet sideways"),
    ("peg-insert-side-v3", "insert the peg sideways into the hole"),
    ("peg-unplug-side-v3", "unplug the peg sideways"),
    ("soccer-v3", "kick the soccer ball into the goal"),
    ("stick-push-v3", "grasp the stick and push the box with it"),
    ("stick-pull-v3", "grasp the stick and pull the box with it"),
    ("push-v3", "push the puck to the goal"),
    ("push-wall-v3", "bypass the wall and push the puck to the goal"),
    ("push-back-v3", "pull the puck to the goal"),
    ("reach-v3", "reach the goal position"),
    ("reach-wall-v3", "bypass the wall and reach the goal"),
    ("shelf-place-v3", "pick and place the puck onto the shelf"),
    ("sweep-into-v3", "sweep the puck into the hole"),
    ("sweep-v3", "sweep the puck off the table"),
    ("window-open-v3", "push and open the window"),
    ("window-close-v3", "push and close the window"),
];

/// The MT10 suite.
pub const MT10: &[&str] = &[
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
];

pub fn instruction(task: &str) -> Option<&'static str> {
    TASKS.iter().find(|(t, _)| *t == task).map(|(_, i)| *i)
}

/// The task whose instruction is `instruction`, if it is one of Meta-World's.
pub fn task_of_instruction(instruction: &str) -> Option<&'static str> {
    TASKS.iter().find(|(_, i)| *i == instruction).map(|(t, _)| *t)
}

/// Task names with the suites `mt10` / `mt50` expanded, duplicates dropped,
/// order kept. An unknown name is an error that lists the valid ones.
pub fn expand(names: &[String]) -> Result<Vec<String>, String> {
    let mut out: Vec<String> = Vec::new();
    let mut push = |t: &str| {
        if !out.iter().any(|o| o == t) {
            out.push(t.to_string());
        }
    };
    for name in names {
        match name.as_str() {
            "mt10" => MT10.iter().for_each(|t| push(t)),
            "mt50" => TASKS.iter().for_each(|(t, _)| push(t)),
            t if instruction(t).is_some() => push(t),
            t => {
                let valid: Vec<&str> = TASKS.iter().map(|(t, _)| *t).collect();
                return Err(format!("unknown Meta-World task `{t}`; valid tasks: mt10, mt50, {}", valid.join(", ")));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifty_tasks_with_distinct_instructions() {
        assert_eq!(TASKS.len(), 50);
        let mut ins: Vec<&str> = TASKS.iter().map(|(_, i)| *i).collect();
        ins.sort();
        ins.dedup();
        assert_eq!(ins.len(), 50);
        assert!(MT10.iter().all(|t| instruction(t).is_some()));
    }

    #[test]
    fn expands_suites_and_rejects_unknown_names() {
        assert_eq!(expand(&["mt10".into(), "reach-v3".into()]).unwrap().len(), 10);
        assert_eq!(expand(&["mt50".into()]).unwrap().len(), 50);
        let e = expand(&["rech-v3".into()]).unwrap_err();
        assert!(e.contains("rech-v3") && e.contains("reach-v3"), "{e}");
    }
}
