"""Simulator throughput: agent-steps per second through the TorchRL env step (random actions).

Measures microtraffic's roundabout (8 learning cars per world) with features at ``num_envs`` in
{1, 64, 1024} and raster at {1, 64, 256, 1024} (1024 skipped with ``--quick``), the bare step at
1024 envs with features (one random action reused, so no action sampling in the loop), and in
the same run highway-env ``roundabout-v0`` and VMAS ``navigation`` and ``road_traffic``; then
prints ratios and the machine.

Units. An agent-step is one vehicle advancing one env step. microtraffic steps ``dt = 0.2`` s of
simulated time; highway-env's ``roundabout-v0`` env step is 1 s (15 simulation sub-steps at its
default policy frequency of 1 Hz), so its vehicle-steps are counted per env step for every
vehicle on its road, and the simulated-seconds ratio (vehicle-seconds of traffic per wall-clock
second) is printed too. VMAS agents are counted per env step (``dt = 0.1`` s).

Usage: ``python benchmarks/sim_throughput.py [--quick] [--threads N] [--tune-allocator]
[--no-peers]``.

What it printed on the development VM (2 vCPUs, Linux 6.18, torch 2.13.0 CPU, torchrl 0.14.1),
three ``--quick`` runs one after the other with the machine otherwise idle (load average
0.0-0.6), in agent-steps/s:

=================================  =======  =======  =======  =======
num_envs                           1        64       256      1024
=================================  =======  =======  =======  =======
features, 1 thread                 4,615    190,240  -        645,352
features bare step, 1 thread       -        -        -        641,450
raster, 1 thread                   3,546    12,328   11,202   -
features, 1 thread, tune-alloc.    4,433    188,467  -        664,999
features bare step, same           -        -        -        675,781
raster, 1 thread, tune-alloc.      3,690    29,809   34,126   -
features, 2 threads, tune-alloc.   4,465    171,646  -        889,136
features bare step, same           -        -        -        921,500
raster, 2 threads, tune-alloc.     3,649    43,321   55,635   -
=================================  =======  =======  =======  =======

(``--quick --threads 1``; ``--quick --threads 1 --tune-allocator --no-peers``; ``--quick
--threads 2 --tune-allocator --no-peers``. The bare step is as fast as the loop that samples
random actions: sampling costs nothing measurable.)

Peers in the first run: highway-env ``roundabout-v0`` 225.0 vehicle-steps/s, so features at
1024 envs is 2,869x its vehicle-steps/s (574x in simulated vehicle-seconds per second, our step
being 0.2 s); VMAS ``navigation`` 1,240 / 61,642 / 257,477 agent-steps/s at 1 / 64 / 1024 envs
(microtraffic features 3.72x / 3.09x / 2.51x); ``road_traffic`` 190 / 1,464 at 1 / 64 envs
(24x / 130x), too slow to run at 1024 envs here.

Against the targets, on an idle machine: highway-env >= 1000x is met (2,869x); features
>= 500k agent-steps/s at 1024 envs is met end to end (645k with 1 thread, 889k with 2);
raster >= 30k is met only with ``--tune-allocator`` (34k at 256 envs with 1 thread, 43k / 56k
at 64 / 256 envs with 2), not with the default allocator (11-12k).

The raster rows above are of the float32 raster. With uint8 layers and the training-loop rows
(the main job's styled roundabout, 8 cars per lane: the bare env step against one training
worker's collect + loss + backward + push through ``SharedMemoryLink``, per lane count), one
``--quick --no-peers --threads 1`` run printed, with other jobs on both cores (load average
4.8, so compare within a row only):

=================================  =======  =======  =======  =======
num_envs                           1        64       256      1024
=================================  =======  =======  =======  =======
features, 1 thread                 2,573    75,741   -        273,497
raster (uint8), 1 thread           2,332    32,234   17,301   -
=================================  =======  =======  =======  =======

==========================  =====  =====  =====  =====
lanes                       1      4      16     64
==========================  =====  =====  =====  =====
env step alone, lane-st/s   115    330    1,065  9,405
one training worker         55     268    832    5,348
ratio (target 0.7)          0.48   0.81   0.78   0.57
==========================  =====  =====  =====  =====

The same rows on the idle machine (load average 0.5; ``--quick --no-peers --threads 1``), the
second run after the critic's values were computed without ``torch.vmap`` (the loss's value
estimator with ``deactivate_vmap=True``: loss + backward of one 64-lane segment 20.8 -> 17.7
ms, of a 16-lane one 6.7 -> 6.4 ms, measured alone):

==========================  =====  =====  =====  ======
lanes                       1      4      16     64
==========================  =====  =====  =====  ======
env step alone, lane-st/s   381    1,479  5,580  16,113
one training worker         216    921    3,081  7,321
ratio (target 0.7)          0.57   0.62   0.55   0.45
second run: env step        414    1,559  5,637  17,652
second run: training worker 246    900    3,156  6,815
second run: ratio           0.59   0.58   0.56   0.39
==========================  =====  =====  =====  ======

A step costs 2.4-2.9 ms at 1-16 lanes and 3.6-4.0 ms at 64: the price is per call, so the
main job's recipe runs 64 lanes per worker. Short rows vary by about 10 % between runs, more
than the loss change moves them. Where one training worker's time goes at 64 lanes (cProfile
of the loop, 8 s, before the change): the collector's rollout 74 % (the env step 52 %, the
policy and the collector's own work 23 %), the loss and backward 20 % (TorchRL's value
estimator 9 % of the loop, 6 % under ``torch.vmap``), the push and the weight copy the rest.

Raster mode through the training loop (``--loop-only --raster-loop --quick --no-peers
--threads 1``, idle machine, the recipe's env with ``obs_mode="raster"`` and the paper's net),
agent-steps/s:

==========================  ======  ======
lanes                       16      64
==========================  ======  ======
env step alone              22,091  24,769
one training worker         642     436
ratio                       0.03    0.02
==========================  ======  ======

A 16-lane segment (1,280 agent-steps) took 1.9 s, and the convolutions were most of it. The
trunk (conv 16@8x8/4 -> conv 32@4x4/2 -> FC 256 on 7 x 84 x 84) is 4.2M multiply-adds per
image; one core ran its forward over 1,280 images in 230 ms (23 G multiply-adds/s), forward
and backward in 3.6x that. A training agent-step needed about nine forwards' worth: the
policy's while collecting, then in the loss (``A2CLoss`` calls actor and critic whole) the
trunk for the values of the states and of the next states, and forward and backward (3.6
each) for the critic's loss and for the actor's log-probabilities: 1.6 ms, which bounded a
worker near 600 agent-steps/s. cProfile of 9 segments (19 s of loop, after the env's one-off
14 s construction, 9.4 s of it precomputing the static layers): backward 6.9 s, the
convolutions' forward 3.8 s, the uint8-to-float conversions 4.0 s, the rest concatenation and
the env. ``tune_allocator()`` in the worker cut a segment from 1.88 to 1.42 s (the float
copies then reuse memory).

``A3CLoss`` now runs a trunk common to actor and critic once with gradients and once on the
next states without, and gives ``A2CLoss`` only the heads (``share_common``): about 5.6
forwards' worth per agent-step instead of 9. The raster rows print both, side by side in one
run (the same command, idle machine, load average 1.3 at the start):

==========================================  ======  ======
lanes                                       16      64
==========================================  ======  ======
env step alone                              27,125  34,794
one training worker, trunk once             1,158   907
one training worker, whole nets (before)    664     435
speed-up                                    1.74x   2.08x
ratio to the env step                       0.04    0.03
==========================================  ======  ======

The issue's 30k agent-steps/s through the loop is a GPU figure: 26x this worker even with the
trunk run once. The features rows of that run (measured while the needed braking behind the
leader was a ninth feature of every vehicle; it is now the env option ``leader_braking``): env
step 385 / 1,486 / 4,882 / 13,996 lane-steps/s at 1 / 4 / 16 / 64 lanes, one training worker
245 / 928 / 2,962 / 7,333, ratios 0.64 / 0.62 / 0.61 / 0.52 (target 0.7).

The env's output without TensorDict's per-entry checks (``microtraffic._tensordicts``: the env
and the style transform build their tensordicts with TensorDict's unchecked constructor, the
reward terms, speeds and rewards are zeroed for empty slots in one pass and handed out as views,
the style's entries are views of its values, and a group that is every slot takes its
per-vehicle weights as they come). The outputs are bitwise the same (120 steps of 4 lanes,
root and next, compared entry by entry). Measured against the commit before
(``git worktree add ../before 90a7e1c``, then ``bench_recipe_env`` in fresh processes of both
checkouts one after the other, 100-step medians, a slower machine than the rows above,
load average 0.5-1.0), env step before / after in ms, and the median ratio over the rounds:

=======  ===================  ===================  ===================  ==========================
lanes    before (ms)          after (ms)           speed-up (median)    rounds
=======  ===================  ===================  ===================  ==========================
1        4.09, 4.06, 3.99     3.68, 3.63, 4.03     1.11x                3
4        4.50, 4.47, 4.23     4.10, 4.08, 4.10     1.10x                3
16       4.95, 5.41, 5.97     4.70, 4.53, 5.12     1.17x                3
64       6.85-8.98            6.69-8.68            1.02x (0.79-1.15x)   7
=======  ===================  ===================  ===================  ==========================

So about a tenth off a step at 1-16 lanes, and nothing measurable at 64 lanes, where the
world's own ops are most of the step; the 3x per-call cut the throughput issue asks for stays
missed (about 680 tensor ops a step remain, 166 of them in the relation pass, at about 5 us
each, dispatch and Python included, on this machine). ``--loop-only`` rows of both checkouts,
two runs each, in turns (before / after, lane-steps/s of one training worker): 165, 154 / 165,
161 at 1 lane; 628, 605 / 618, 668 at 4; 1,832, 2,008 / 2,113, 1,725 at 16; 4,880, 5,279 /
5,895, 5,305 at 64; the ratio to the env step 0.52-0.69 before and 0.55-0.80 after (target
0.7): within the noise of these runs, the loop is as far from its target as before.

The loss's TD(1) targets with the critic evaluated only on the next states the recursion reads
(``A3CLoss._td1_returns``: the segment's last step and the steps after a truncation, about a
tenth of them, where TorchRL's ``TD1Estimator`` evaluates every next state and stacks the two
copies first; the recursion is still TorchRL's). Measured against the commit before
(``git worktree add ../before 0a57aa4``), on a busier machine than the rows above (load average
1.6-2.7). The targets of one collected segment, the two ways in one process, interleaved, 20
calls each, three rounds: 13.0-16.9 -> 8.9-12.0 ms at 64 lanes, 5.0-5.7 -> 3.6-4.3 ms at 16
lanes (the critic's forward over the segment alone: 4.5-9.5 and 1.4 ms). Raster mode, where
the next states went through the paper's convolutional trunk too, ``bench_training_loop(16, 8,
"raster")`` in fresh processes of both checkouts, two rounds in turns: 553, 502 -> 802, 709
agent-steps/s (1.41-1.45x). In features mode a 64-lane segment's loss and backward (35-42 ms)
and the loop's rows moved less than these runs' noise (``--loop-only`` rows varied up to 2x
between runs of the same checkout on this machine): the loop stays short of its 0.7.

The critic run once over a segment's states (its values for the advantage keep their gradient
for the critic's loss, where ``A2CLoss.loss_critic`` ran it a second time), against the commit
before, fresh processes of both checkouts in turns, idle machine: loss and backward of one
64-lane segment 25.9, 29.8 -> 23.0, 22.1 ms (medians of 5 x 40 calls). ``--loop-only --quick
--no-peers --threads 1``, three rounds each in turns, one training worker's lane-steps/s
before / after: 142, 142, 179 / 140, 155, 168 at 1 lane; 555, 599, 631 / 509, 641, 579 at 4;
1,898, 2,031, 2,096 / 1,568, 2,035, 1,998 at 16; 5,305, 5,175, 5,698 / 5,231, 5,891, 5,257
at 64; the ratio to the env step 0.54-0.97 before and 0.54-0.75 after: again within the noise
of these rows, and the loop's median ratio (0.63 / 0.64) is short of its 0.7.

The collector told the env's device (it cast the whole step tensordict to it, a copy of every
entry, before each env step) and the shared MLP bound to its weights once
(``microtraffic.shared_mlp``), against the commit before, three ``--loop-only --quick
--no-peers --threads 1`` runs of each checkout in turns on the idle machine (load average
0.5-1.0), one training worker's ratio to the env step:

==========================  ================  ================
lanes                       before            after
==========================  ================  ================
1                           0.68, 0.64, 0.69  0.77, 0.75, 0.77
4                           0.65, 0.69, 0.64  0.73, 0.70, 0.74
16                          0.63, 0.70, 0.66  0.75, 0.71, 0.70
64 (the main job's)         0.65, 0.60, 0.55  0.64, 0.69, 0.59
==========================  ================  ================

The worker's lane-steps/s at 64 lanes: 5,900, 5,833, 5,564 before, 6,101, 6,231, 6,346 after.
Four more runs later the same hour (two of that checkout, two of the next, which names the nets'
device and the env's apart, the same work per step) gave 0.71-0.77 at 1 lane, 0.68-0.69 at 4,
0.69-0.70 at 16 and 0.54-0.59 at 64. So the loop reaches its 0.7 at 1 lane, sits at it within
these rows' noise (0.65-0.75) at 4 and 16, and stays short of it at 64, where a segment of 640
lane-steps spends about 75 ms collecting (60 in the env step), 14 ms in the loss's forward
and 7 ms in its backward, and a third of the loss and backward is the nets' ``torch.tanh``.

Fewer ops in the world's step (both bumpers of a body through the route tables in one pass,
both bumpers of the leader search in one, the crash test's bounding-circle reach and "other
slot" mask made once, the entry gap in one ``where``, nothing placed when nobody is admitted,
the random draws still taken): 691 -> 598 tensor calls per step of the
main job's env at 1 lane (counted with a ``TorchFunctionMode``), the outputs the same bit for
bit (120 steps at 1, 4 and 64 lanes) and a seeded one-worker run's final weights too.
``bench_recipe_env`` of both checkouts in fresh processes, in turns, three rounds, idle
machine, ms per step before -> after (timed with an early exit in the admission too, which
rarely fired at these demands and cost 5 calls a step, so it was taken out after):

=======  ===================  ===================  ==========
lanes    before               after                speed-up
=======  ===================  ===================  ==========
1        3.95, 3.88, 3.81     3.51, 3.57, 3.52     1.10x
4        4.45, 4.24, 3.94     3.77, 3.80, 3.80     1.12x
16       4.71, 4.96, 4.61     4.66, 4.78, 4.51     1.01x
64       7.05, 6.71, 6.80     6.30, 6.09, 6.53     1.08x
=======  ===================  ===================  ==========

(the speed-up of the rounds' medians). About a tenth, as the op count predicts; the 3x
per-call cut stays missed: about 600 calls a step remain, 136 of them in the relation pass,
59 in the features, 43 in the events, and TorchRL's step around them (the ``step_mdp`` copy
of the root, the transforms' clones) is about a fifth of a 1-lane step in cProfile.
Two ``--loop-only --quick --no-peers --threads 1`` runs after it, the machine idle: one
training worker's ratio to the env step 0.72, 0.73 at 1 lane; 0.71, 0.73 at 4; 0.68, 0.68 at
16; 0.58, 0.61 at 64 (6,795 and 7,002 lane-steps/s, against 6,101-6,346 a session before).

``--rounds N`` repeats the main job's rows N times, env step and training worker in turns, and
prints the median ratio: single rounds of one checkout on this machine spread wider (0.53-0.88
at 16 lanes in one run) than the loop's distance to its 0.7. ``--loop-only --quick --no-peers
--threads 1 --rounds 5`` on a day the machine ran slower (a 64-lane env step 7.0-8.4 ms, the
env build 7.3-10.0 s), median (min-max) ratio: 0.67 (0.64-0.77) at 1 lane, 0.75 (0.58-0.80)
at 4, 0.68 (0.53-0.88) at 16, 0.65 (0.61-0.77) at 64: met at 4 lanes, short by 0.02-0.05
elsewhere.

Raster memory and allocation (``--raster-memory``: each row in a fresh process, 30 steps of
random actions at 256 and 1024 roundabouts, 120 at 64, idle machine). Before: building a
raster env peaked at 8.9 MB per roundabout, 22 observations' worth (a ``Bounded(0, 1)`` pixels
spec's full-size low/high, cast while its ``Composite`` was built: 4.5 GB at 512
roundabouts), and a step's own peak was 2.7 observations (the static layers gathered into a
temporary, then copied). After (``Binary`` spec, the gather written straight into the
output), peak memory per env over the built env, in observations of 395 kB (target 2.5):

=============================  ========  ========  ========
num_envs                       64        256       1024
=============================  ========  ========  ========
peak over the built env        3.2-4.9   2.23      2.28
peak over the import           6.4-8.3   2.94      2.48
=============================  ========  ========  ========

(the marginal peak per env from 64 to 1024 roundabouts: 2.09-2.27; at 64 the allocator's
slack, 40-90 MB whatever the batch, is most of it). The speed, ``THP_MEM_ALLOC_ENABLE=0`` (the
baseline: glibc maps every fresh tensor above 32 MB anew, and its pages fault in 4 kB at a
time) against ``=1`` (PyTorch's transparent huge pages, which a raster env now sets when it is
built), in agent-steps/s, two runs:

=============================  ===============  ===============  ===============
num_envs                       64               256              1024
=============================  ===============  ===============  ===============
huge pages off                 43,723 / 40,380  23,416 / 23,818  24,912 / 25,247
huge pages on (the default)    37,295 / 40,591  59,041 / 61,028  76,912 / 76,026
speed-up                       0.85x / 1.01x    2.52x / 2.56x    3.09x / 3.01x
=============================  ===============  ===============  ===============

(the first run's 64 row had 30 steps, the second 120; three 200-step pairs at 64 gave
0.95-1.06x). So the cost per agent now falls as the batch grows (25 us at 64, 16 at 256, 13 at
1024); with huge pages off it rose from 64 to 256. Features mode's env step moved within
noise (1, 64, 1024, 4096 envs, two pairs: 0.97-1.04x), but its 64-lane training loop ran a
few percent slower with huge pages on (``--loop-only`` rows, four runs each in turns:
6,104-7,179 against 7,062-7,676 lane-steps/s), so only raster envs turn them on.

What a raster env costs its process once, and what each roundabout adds. Dividing the peak
over the import by the batch (the rows above) charges every roundabout a share of costs paid
once whatever the batch: a one-roundabout raster env's process peaked 117-128 MB over the
bare import (libtorch's code paged in, thread pools, the layout's static layers and their
build), a third of a 64-roundabout batch's peak. ``--raster-memory`` now also prints the peak
per roundabout past the first, ``(peak(N) - peak(1)) / (N - 1)`` in fresh processes (one
roundabout's peak: 488.4-489.3 MB in four processes of five, 499.6 in the fifth, where the
import's RSS moved by tens of MB; a warm-up in the same process instead, a one-roundabout env
built, stepped and dropped before the peak is reset, spread 1.7-4.2 observations over five
runs at 64 roundabouts). The static layers' build also rendered every route's world layers
in float32 at once (``[R, 3, H, W]``, 29.6 MB for the built-in roundabout's six routes, more
for five arms); it now renders one route at a time, the table bit for bit the same, and a
pool of drawn layouts writes each layout's rows straight into the one table, where it held
the table three times over (the recipe's 16 drawn layouts at 16 lanes: a build peak of 3.5
GB over the import before, 1.54 GB after, the table itself 1.16 GB). A
one-roundabout env's peak over the import, three fresh processes each, before -> after:
146.1-146.6 -> 116.8-117.6 MB; 64 roundabouts 147.7-192.0 -> 142.8-154.9 MB. Two
``--raster-memory --threads 1`` runs after it, idle machine, in observations of 395 kB
(target 2.5):

=====================================  =========  =========  =========
num_envs                               64         256        1024
=====================================  =========  =========  =========
peak over a one-roundabout env's peak  1.28/0.66  1.89/1.68  2.19/2.21
peak over the built env                1.88/3.89  2.22/2.48  2.37/2.31
peak over the import                   5.89/5.63  3.04/2.92  2.48/2.52
=====================================  =========  =========  =========

So what each roundabout adds stays under 2.5 observations from 64 roundabouts up (the root's
and the next step's, less what the allocator reuses at small batches), and the peak over the
bare import comes near 2.5 only at 1024 roundabouts (2.48 and 2.52), where the one-off 117 MB
is spread thin.
The table's raster rows now run in fresh processes too, started with the huge pages (one
``--quick --no-peers --threads 1`` run, idle machine): 2,521 / 47,078 / 56,702 agent-steps/s at
1 / 64 / 256 roundabouts, the cost per agent falling as the batch grows.
The raster training-loop rows (``--raster-loop``, each lane count in a fresh process, as a
raster training's worker runs: with the huge pages it inherits from the trainer), one
training worker's agent-steps/s with ``THP_MEM_ALLOC_ENABLE=0`` / ``=1``, idle machine:

==========================================  ===============  ===============
lanes                                       16               64
==========================================  ===============  ===============
env step alone                              22,802 / 24,019  50,475 / 45,799
one training worker                         1,020 / 1,456    824 / 1,022
the worker with the whole nets in the loss  622 / 779        415 / 603
==========================================  ===============  ===============

So 1.43x / 1.24x on the worker (a segment's uint8-to-float conversions and the convolutions'
activations are the large fresh tensors there); a 60-second ``microtraffic train --recipe
roundabout --env obs_mode=raster --env num_envs=16`` collected 13,280 frames against 8,480.
The worker is still bound by the convolutions, as above, and costs more per agent at 64 lanes
than at 16 (a 64-lane segment's float images are 1 GB); the 30k through the loop stays a GPU
figure (21x this worker).

Building the main job's env, what every A3C worker pays before its first step (the
``--loop-only`` build row: 64 lanes, its 16 drawn layouts compiled and the world's conflict
tables, in a fresh process, imports left out). The position map's distances taken once per
route against every route's samples (one ``cdist`` per route instead of one per pair), each
lane's fine centreline resampled once instead of once per lane pair, and the footprint contacts
of a route pair made once for both orders (the test is symmetric: one is the other's
transpose): 7.78, 8.37, 8.17, 7.95, 8.06 -> 6.32, 6.28, 6.21, 6.29, 6.98 s, fresh processes of
both checkouts in turns, idle machine. Every table (the compiled networks' and the conflict
tables for cars and for cars with trucks) is the same bit for bit on 52 layouts: 48 drawn from
the recipe's distribution with three seeds, the built-in roundabout, a 6-arm, a short-armed
one and the intersection. What is left is the distance matrices' arithmetic (``torch.cdist``
on float64 samples about every metre), not calls.

Compiled kernels, tried and not kept: ``torch.compile`` (inductor on the CPU,
``dynamic=False``) of the relation pass, the features and the step's events as three functions
took a 16-lane step of the recipe's env from 5.64 to 4.86 ms (1.16x; 4.5 s of compiling at the
start, in every worker), timed as ``bench_recipe_env`` times it, 500 steps. ``World.step``
compiled whole split into 8 graphs (the crash test's data-dependent ``nonzero``, the random
draws) and was slower than eager: 7.89 against 4.32 ms at 1 lane. Neither comes near the 3x
per-call cut, which needs fewer ops per step rather than faster ones.

A cheaper tanh for the nets, tried twice and not kept. On this machine's CPU (AMD EPYC, AVX2)
``torch.tanh`` of a ``[5120, 64]`` float tensor, a 64-lane segment's hidden layer in the loss,
took 1.15 ms where ``torch.sigmoid`` took 0.32 ms (1 thread), and the profiler put 30 % of the
loss's forward and backward in ``aten::tanh``. The first try, ``2 sigmoid(2x) - 1`` written
with two fresh temporaries, changed one 64-lane segment's loss forward and backward from 24.8
to 24.4 ms: nothing measurable. The reason was the allocator, not the math: two freed
temporaries of 1.3 MB let glibc trim the heap, and the next call faulted the pages in again
(that form cost 2.0-2.2 ms per call with the default allocator, 0.45 ms with
``tune_allocator()``). The second try wrote it with one temporary worked in place
(``torch.mul(x, 2).sigmoid_().mul_(2).sub_(1)``; with gradients an autograd function whose
backward is ``tanh_backward`` of its output; within 2.5e-7 of ``torch.tanh``, the gradients
within 1e-6): 0.43-0.48 ms per call without gradients, 0.83-0.87 ms forward and backward
against 1.32-1.39 ms, and in one process, six alternating rounds: a 64-lane segment's loss
forward and backward 23.1 -> 21.2 ms, the policy's sampling step 1.22 -> 1.11 ms, about 3 ms
of a 120-ms segment (the loop's own rows vary by more than that between runs). It was not kept
because the seeded learning test of the traffic nets (``tests/test_traffic_a3c.py``, 64 lanes,
300k frames) then passed 7 of seeds 0-9, all ten of which pass with torch's tanh: the safety
margin against the safest constant driver came out 0.023 lower on average over the eight
seeds run both ways (paired, -0.063 to +0.046). The functions agree to a few ulps and no
mechanism was found, so this is likely a different draw of a chaotic run, but a 3 % step is not
worth drivers that might be less safe until a wider comparison says otherwise.

These are upper figures: the VM's two cores are shared. Earlier runs of the same features mode
while a two-worker A3C training used both cores printed 379-471k at 1024 envs with 1 thread, and
5-12k with 2 threads (OpenMP threads oversubscribed): use 1 thread on shared cores.

What profiling found:

* The step is dominated by the pairwise relation pass (``sim/interaction.py``): a handful of
  gathers from the route tables and about forty element-wise ops on ``[E, N, N, K]``. Advanced
  indexing (``t[idx]``) on CPU was several times slower than ``torch.take`` / ``index_select``
  on the same data, and reading bool flags out of a packed float table with strides cost more
  than the arithmetic; both were replaced.
* An in-place ``|=`` on the slot mask aliased the "acted" output of the same step (a test caught
  it); state tensors are now rebound, never mutated, inside ``World.step``.
* Raster mode is bound by memory traffic, not arithmetic: a fresh float32 ``[E, n, 7, 84, 84]``
  tensor is 197 kB per agent, and filling a freshly allocated (page-faulting) buffer costs
  several times more than filling one in place, hence ``tune_allocator()``. Static layers
  (navigable space, own path, give-way lines) are precomputed every metre of every route,
  bit-packed (1 byte per pixel) and gathered; obstacles are splatted as ~55 points per footprint
  and written with one ``index_put_``; the output is written once (no ``cat``/``where`` passes).
  The affine-grid crop is only used once, at construction.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

CARS = 8  # learning cars per roundabout


def _rate(step: Callable[[], int], seconds: float, warmup: int = 3, min_steps: int = 3) -> float:
    """Agent-steps per second of ``step`` (which returns the agent-steps it did)."""
    for _ in range(warmup):
        step()
    done, n, t0 = 0, 0, time.perf_counter()
    while n < min_steps or time.perf_counter() - t0 < seconds:
        done += step()
        n += 1
    return done / (time.perf_counter() - t0)


def bench_microtraffic(num_envs: int, obs_mode: str, seconds: float, cars: int = CARS,
                       sample: bool = True) -> float:
    """Agent-steps/s of the TorchRL env step; ``sample=False`` reuses one random action
    (the bare step: no action sampling in the loop)."""
    from microtraffic import envs

    env = envs.make("roundabout", num_envs=num_envs, typologies={"car": cars},
                    obs_mode=obs_mode, seed=0)
    state = {"td": env.reset()}
    action = env.rand_action(state["td"].clone())["car", "action"].clone()

    def step() -> int:
        if sample:
            td = env.rand_action(state["td"])
        else:
            td = state["td"].set(("car", "action"), action)
        _, state["td"] = env.step_and_maybe_reset(td)
        return num_envs * cars

    return _rate(step, seconds)


def _recipe_env(lanes: int, obs_mode: str = "features"):
    """The main job's env (the shipped roundabout recipe, with its style transform)."""
    from microtraffic import recipes
    from microtraffic.envs import make_with_transforms

    spec = recipes.load_recipe("roundabout")["env"]
    kwargs = {**spec["kwargs"], "num_envs": lanes, "seed": 0, "obs_mode": obs_mode}
    if obs_mode == "raster":
        kwargs.pop("leader_braking", None)  # a feature: the raster has none
    return make_with_transforms(spec["name"], transforms=spec["transforms"], **kwargs)


def bench_recipe_env(lanes: int, seconds: float, obs_mode: str = "features") -> float:
    """Lane-steps/s of the main job's env step alone (TorchRL ``step_and_maybe_reset``, one
    action reused): what a training worker could reach if learning cost nothing."""
    env = _recipe_env(lanes, obs_mode)
    state = {"td": env.reset()}
    action = env.rand_action(state["td"].clone())["car", "action"].clone()

    def step() -> int:
        td = state["td"].set(("car", "action"), action)
        _, state["td"] = env.step_and_maybe_reset(td)
        return lanes

    return _rate(step, seconds)


def probe_build(lanes: int) -> float:
    """Seconds to build the main job's env in this (fresh) process: what every A3C worker
    pays before its first step (its 16 drawn layouts compiled, the world's conflict tables)."""
    from microtraffic import envs, recipes  # noqa: F401  (imports are not the build)

    start = time.perf_counter()
    _recipe_env(lanes)
    return time.perf_counter() - start


def bench_training_loop(lanes: int, seconds: float, obs_mode: str = "features",
                        share_common: bool = True) -> float:
    """Lane-steps/s of one A3C worker's loop on the main job's recipe: the real worker code
    (``microtraffic.a3c.worker._loop``: collector, loss, backward, push, weight copy) run in
    this process, timed after its first segments. ``share_common=False`` gives the worker's
    loss the whole networks (a trunk common to actor and critic then runs four times per
    segment, as in ``A2CLoss``): the baseline of the raster rows."""
    import functools

    import torch.multiprocessing as mp

    from microtraffic import recipes
    from microtraffic.a3c import A3C, worker
    from microtraffic.a3c.links import SharedMemoryLink
    from microtraffic.a3c.messages import ProgressTally, Shared
    from microtraffic.a3c.worker import _loop
    from microtraffic.objectives import A3CLoss

    recipe = recipes.load_recipe("roundabout")
    config = _config(recipe, lanes, seconds)
    env_factory = functools.partial(_recipe_env, lanes, obs_mode)
    trainer = A3C(env_factory, recipes.nets_factory(recipe), config, progress=False,
                  logger=None)
    ctx = mp.get_context("spawn")
    shared = Shared(trainer.global_nets, trainer.optimizers, ctx.Value("q", 0),
                    ctx.Value("q", 0), ctx.Event(), ctx.Queue(), ctx.Lock())
    marks: list[tuple[float, int]] = []

    def stop_here() -> bool:  # called once per segment: the clock of the measurement
        marks.append((time.perf_counter(), shared.frames.value))
        return marks[-1][0] - marks[0][0] > seconds and len(marks) > 5

    class WorkerLoss(A3CLoss):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, share_common=share_common, **kwargs)

    worker.A3CLoss = WorkerLoss  # type: ignore[misc]
    try:
        _loop(0, env_factory, recipes.nets_factory(recipe), config, SharedMemoryLink(shared),
              ProgressTally(0, 1e9), stop_here)
    finally:
        worker.A3CLoss = A3CLoss  # type: ignore[misc]
    (t0, f0), (t1, f1) = marks[2], marks[-1]  # after the first segments (warm-up)
    return (f1 - f0) / (t1 - t0)


def _config(recipe: dict, lanes: int, seconds: float):
    from microtraffic.a3c import A3CConfig

    return A3CConfig(**{**recipe["a3c"], "num_workers": 1}, total_frames=10**12,
                     checkpoint_interval=None)


def _vm_bytes(key: str) -> int:
    """A ``/proc/self/status`` figure in bytes (Linux): ``VmRSS`` now, ``VmHWM`` its peak."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {key} in /proc/self/status")


def probe_raster_memory(num_envs: int, steps: int) -> dict[str, float]:
    """Run in a fresh process: the raster env's peak resident memory over ``steps`` steps
    (TorchRL ``step_and_maybe_reset``, random actions), per env, beside the bytes of one step's
    observation (8 cars x 7 x 84 x 84 uint8 per roundabout), and the step's agent-steps/s."""
    from microtraffic import envs

    imported = _vm_bytes("VmRSS")
    env = envs.make("roundabout", num_envs=num_envs, typologies={"car": CARS},
                    obs_mode="raster", seed=0)
    built = _vm_bytes("VmRSS")
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        _, td = env.step_and_maybe_reset(env.rand_action(td))
    rate = num_envs * CARS * steps / (time.perf_counter() - t0)
    peak = _vm_bytes("VmHWM")
    obs = td["car", "pixels"][0].numel() * td["car", "pixels"].element_size()
    return {"rate": rate, "obs": obs, "over_import": (peak - imported) / num_envs,
            "over_built": (peak - built) / num_envs, "peak": peak}


def probe_raster_loop(lanes: int, seconds: float) -> list[float]:
    """Run in a fresh process: agent-steps/s of the raster env step alone, of one training
    worker, and of one whose loss runs the whole networks (the trunk four times)."""
    return [bench_recipe_env(lanes, seconds, "raster") * CARS,
            bench_training_loop(lanes, max(seconds * 5, 5.0), "raster") * CARS,
            bench_training_loop(lanes, max(seconds * 5, 5.0), "raster",
                                share_common=False) * CARS]


def _in_fresh_process(*argv: str, env: dict[str, str] | None = None) -> Any:
    """This script run with ``argv`` in a new interpreter; its last line of output, as JSON."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, __file__, *argv], env={**os.environ, **(env or {})},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_raster_memory(sizes: tuple[int, ...], steps: int) -> None:
    """The raster env's memory and speed per size, each in a fresh process, with PyTorch's
    huge-page allocation off (``THP_MEM_ALLOC_ENABLE=0``, the baseline) and on (what a raster
    env sets when it is built), side by side."""
    print("raster env step, fresh process per row, 8 cars per roundabout: agent-steps/s with "
          "THP_MEM_ALLOC_ENABLE=0 | =1 (what a raster env sets) | speed-up; peak memory per "
          "env over the built env, over the import, and over a one-roundabout env's peak "
          "(each env past the first), in observations (target 2.5)")
    peaks: dict[int, float] = {}
    # what any raster env costs a process once (libtorch's code paged in, thread pools, the
    # layout's static layers and their build): a one-roundabout env's peak, subtracted below
    one = _in_fresh_process("--probe-raster-memory", "1", str(steps),
                            env={"THP_MEM_ALLOC_ENABLE": "1"})["peak"]
    for n in sizes:
        got = {}
        n_steps = max(steps, steps * 256 // n)  # at least a second of stepping per row
        for thp in ("0", "1"):
            got[thp] = _in_fresh_process("--probe-raster-memory", str(n), str(n_steps),
                                         env={"THP_MEM_ALLOC_ENABLE": thp})
        on = got["1"]
        peaks[n] = on["peak"]
        print(f"  num_envs={n:5d}: {got['0']['rate']:9,.0f} | {on['rate']:9,.0f} | "
              f"{on['rate'] / got['0']['rate']:5.2f}x; {on['over_built'] / 1e3:6.0f} kB = "
              f"{on['over_built'] / on['obs']:.2f} obs over the built env, "
              f"{on['over_import'] / on['obs']:.2f} over the import, "
              f"{(on['peak'] - one) / (n - 1) / on['obs']:.2f} over a one-roundabout env's "
              f"peak (one observation {on['obs'] / 1e3:.0f} kB)")
    if len(sizes) > 1:
        lo, hi = sizes[0], sizes[-1]
        slope = (peaks[hi] - peaks[lo]) / (hi - lo)
        print(f"  marginal peak per env from {lo} to {hi} envs: {slope / 1e3:.0f} kB = "
              f"{slope / on['obs']:.2f} observations")


def bench_highway(seconds: float) -> tuple[float, float] | None:
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("roundabout-v0")
    env.reset(seed=0)
    cfg = env.unwrapped.config
    step_seconds = 1.0 / cfg["policy_frequency"]

    def step() -> int:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n = len(env.unwrapped.road.vehicles)
        if term or trunc:
            env.reset()
        return n

    rate = _rate(step, seconds, warmup=2)
    return rate, rate * step_seconds


def bench_vmas(scenario: str, num_envs: int, seconds: float) -> float | None:
    try:
        from torchrl.envs.libs.vmas import VmasEnv
    except ImportError:
        return None
    try:
        env = VmasEnv(scenario, num_envs=num_envs, device="cpu", seed=0)
    except Exception as err:  # a scenario may need files or options we do not have
        print(f"  vmas {scenario}: not run ({type(err).__name__}: {err})")
        return None
    n_agents = env.n_agents
    state = {"td": env.reset()}

    def step() -> int:
        td = env.rand_action(state["td"])
        _, state["td"] = env.step_and_maybe_reset(td)
        return num_envs * n_agents

    return _rate(step, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (about a minute)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--seconds", type=float, default=None, help="time per measurement")
    parser.add_argument("--no-peers", action="store_true", help="skip highway-env and VMAS")
    parser.add_argument("--raster-loop", action="store_true",
                        help="also the training-loop rows in raster mode (16 and 64 lanes)")
    parser.add_argument("--loop-only", action="store_true",
                        help="only the main job's rows (env step against training worker)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="the main job's rows this many times, env step and training "
                             "worker in turns, with the median ratio (this machine's runs "
                             "vary more than the loop's distance to its target)")
    parser.add_argument("--tune-allocator", action="store_true",
                        help="call microtraffic.sim.raster.tune_allocator() first (glibc)")
    parser.add_argument("--raster-memory", action="store_true",
                        help="only the raster env's peak memory per env and its speed with "
                             "huge-page allocation off and on (fresh processes)")
    parser.add_argument("--probe-raster-memory", nargs=2, type=int, metavar=("ENVS", "STEPS"),
                        help=argparse.SUPPRESS)  # one row of --raster-memory, in its process
    parser.add_argument("--probe-raster-loop", nargs=2, type=float,
                        metavar=("LANES", "SECONDS"),
                        help=argparse.SUPPRESS)  # one row of --raster-loop, in its process
    parser.add_argument("--probe-raster-rate", nargs=2, type=float,
                        metavar=("ENVS", "SECONDS"),
                        help=argparse.SUPPRESS)  # one raster row of the table, in its process
    parser.add_argument("--probe-build", type=int, metavar="LANES",
                        help=argparse.SUPPRESS)  # the build row of --loop-only, in its process
    parser.add_argument("--probe-threads", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if (args.probe_raster_memory or args.probe_raster_loop or args.probe_raster_rate
            or args.probe_build):
        import json

        torch.set_num_threads(args.probe_threads)
        if args.tune_allocator:
            from microtraffic.sim.raster import tune_allocator

            tune_allocator()
        if args.probe_raster_memory:
            out: Any = probe_raster_memory(*args.probe_raster_memory)
        elif args.probe_build:
            out = probe_build(args.probe_build)
        elif args.probe_raster_loop:
            out = probe_raster_loop(int(args.probe_raster_loop[0]), args.probe_raster_loop[1])
        else:
            out = bench_microtraffic(int(args.probe_raster_rate[0]), "raster",
                                     args.probe_raster_rate[1])
        print(json.dumps(out))
        return
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.tune_allocator:
        from microtraffic.sim.raster import tune_allocator

        print(f"tune_allocator(): {tune_allocator()}")
    seconds = args.seconds or (1.0 if args.quick else 4.0)
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs{load}, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads)")
    if args.raster_memory:
        bench_raster_memory((64, 256, 1024), 10 if args.quick else 30)
        return
    sizes = (1, 64, 1024)
    ours: dict[tuple[int, str], float] = {}
    for obs_mode, mode_sizes in () if args.loop_only else (
            ("features", sizes), ("raster", (1, 64, 256, 1024))):
        for n in mode_sizes:
            if obs_mode == "raster" and n == 1024 and args.quick:
                continue
            budget = seconds if n < 256 else max(seconds, 2.0)
            if obs_mode == "raster":  # a fresh process, with the huge pages a worker inherits
                rate = _in_fresh_process(
                    "--probe-raster-rate", str(n), str(budget),
                    "--probe-threads", str(torch.get_num_threads()),
                    *(["--tune-allocator"] if args.tune_allocator else []),
                    env={"THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE", "1")})
            else:
                rate = bench_microtraffic(n, obs_mode, budget)
            ours[(n, obs_mode)] = rate
            print(f"microtraffic roundabout {obs_mode:8s} num_envs={n:5d}: "
                  f"{rate:12,.0f} agent-steps/s ({n * CARS / rate * 1e3:7.2f} ms per step)")
    if not args.loop_only:
        bare = bench_microtraffic(1024, "features", max(seconds, 2.0), sample=False)
        print(f"microtraffic roundabout features num_envs= 1024, bare step (one action reused, "
              f"no sampling): {bare:12,.0f} agent-steps/s "
              f"({1024 * CARS / bare * 1e3:.2f} ms per step)")
    print("main job's recipe (styled roundabout, 8 cars), lane-steps/s: env step alone | one "
          "training worker | ratio")
    builds = [_in_fresh_process("--probe-build", "64") for _ in range(3)]
    print("  building it at 64 lanes in a fresh process (16 drawn layouts compiled, the "
          "world's conflict tables; every worker pays it before its first step): "
          + " / ".join(f"{b:.2f}" for b in builds) + " s")
    for lanes in (1, 4, 16, 64):
        ratios = []
        for _ in range(args.rounds):
            env_rate = bench_recipe_env(lanes, seconds)
            loop_rate = bench_training_loop(lanes, max(seconds * 3, 3.0))
            ratios.append(loop_rate / env_rate)
            print(f"  lanes={lanes:3d}: {env_rate:9,.0f} | {loop_rate:9,.0f} | "
                  f"{ratios[-1]:5.2f}  ({1e3 * lanes / env_rate:.2f} ms per env step)",
                  flush=True)
        if args.rounds > 1:
            print(f"  lanes={lanes:3d}: median ratio over {args.rounds} rounds "
                  f"{statistics.median(ratios):.2f} (min {min(ratios):.2f}, "
                  f"max {max(ratios):.2f})")
    if args.raster_loop:
        print("the same in raster mode (the paper's observation and net), agent-steps/s "
              f"({CARS} cars per lane): env step alone | one training worker | ratio | the "
              "worker with the whole networks in the loss (the trunk four times) | speed-up")
        for lanes in (16, 64):
            # a fresh process, as a raster training's worker is, started with the huge pages
            # it inherits from the trainer (unless the user set THP_MEM_ALLOC_ENABLE)
            env_rate, loop_rate, whole = _in_fresh_process(
                "--probe-raster-loop", str(lanes), str(seconds),
                env={"THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE", "1")})
            print(f"  lanes={lanes:3d}: {env_rate:9,.0f} | {loop_rate:9,.0f} | "
                  f"{loop_rate / env_rate:5.2f} | {whole:9,.0f} | {loop_rate / whole:5.2f}x")
    if args.no_peers or args.loop_only:  # the peers compare against the rows it skips
        return
    hw = bench_highway(seconds * 2)
    if hw is None:
        print("highway-env: not installed (pip install highway-env)")
    else:
        print(f"highway-env roundabout-v0: {hw[0]:12,.1f} vehicle-steps/s "
              f"({hw[1]:,.1f} simulated vehicle-seconds/s)")
        best = ours[(1024, "features")]
        print(f"  ratio features@1024 / highway-env: {best / hw[0]:,.0f}x vehicle-steps, "
              f"{best * 0.2 / hw[1]:,.0f}x simulated vehicle-seconds")
        if (64, "raster") in ours:
            print(f"  ratio raster@64 / highway-env: {ours[(64, 'raster')] / hw[0]:,.0f}x")
    # road_traffic takes over a minute per step at 1024 envs on 2 cores: measured up to 64
    for scenario, scen_sizes in (("navigation", sizes), ("road_traffic", sizes[:2])):
        for n in scen_sizes:
            rate = bench_vmas(scenario, n, seconds)
            if rate is None:
                break
            mine = ours[(n, "features")]
            print(f"vmas {scenario:12s} num_envs={n:5d}: {rate:12,.0f} agent-steps/s; "
                  f"microtraffic features / vmas = {mine / rate:.2f}x")


if __name__ == "__main__":
    main()
