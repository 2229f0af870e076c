//! Frame captions in the grammar of SPEC §6.2: one clause per interaction,
//! "<instrument> is <verb> tissue", instruments sharing an interaction merged into
//! "<a> and <b> are <verb> tissue", clauses joined with ", " in the order their first
//! instrument appears in the frame's object list.

use crate::data::endovis::Annotation;
use crate::labels;

/// Caption of a frame's objects (tissue objects are skipped). Empty when no instrument is visible.
pub fn caption(objects: &[Annotation]) -> String {
    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
    for o in objects.iter().filter(|o| !o.is_tissue()) {
        match groups.iter_mut().find(|g| g.0 == o.interaction) {
            Some(g) => {
                if !g.1.contains(&o.class) {
                    g.1.push(o.class);
                }
            }
            None => groups.push((o.interaction, vec![o.class])),
        }
    }
    groups
        .iter()
        .map(|(interaction, classes)| {
            let names: Vec<String> = classes
                .iter()
                .map(|&c| labels::instrument_words(c))
                .collect();
            let verb = labels::interaction_verb(*interaction);
            if names.len() == 1 {
                format!("{} is {verb} tissue", names[0])
            } else {
                format!("{} are {verb} tissue", names.join(" and "))
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a(class: usize, interaction: usize) -> Annotation {
        Annotation {
            class,
            bbox: [0, 0, 1, 1],
            interaction,
        }
    }

    #[test]
    fn paper_example_is_reproduced() {
        let objs = [a(0, 0), a(1, 8), a(2, 3), a(3, 8)];
        assert_eq!(
            caption(&objs),
            "bipolar forceps and large needle driver are looping tissue, prograsp forceps is manipulating tissue"
        );
        assert_eq!(caption(&[a(0, 0)]), "");
        assert_eq!(
            caption(&[a(0, 0), a(6, 7)]),
            "suction is suctioning blood tissue"
        );
    }
}
